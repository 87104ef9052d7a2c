"""Writing and reading renders: EXR (float, premultiplied, optional Z) and PNG (sRGB 8-bit).

Both writers go through `atomic_write`, so an interrupted render never leaves a half-written
image where a good one was.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ..errors import NeuvolError
from ..util.atomic import atomic_write


def _check_rgba(rgba: np.ndarray) -> np.ndarray:
    a = np.asarray(rgba)
    if a.ndim != 3 or a.shape[2] != 4:
        raise ValueError(f"expected an (H, W, 4) image, got shape {a.shape}")
    return a


def _check_folder(path: Path) -> None:
    if not path.parent.is_dir():
        raise NeuvolError(f"{path}: folder {path.parent} does not exist")


def save_exr(path: str | os.PathLike, rgba: np.ndarray, depth: np.ndarray | None = None) -> None:
    """float32 R, G, B, A (premultiplied, as EXR defines alpha) and Z when depth is given."""
    import OpenEXR  # optional: only EXR files need it

    path = Path(path)
    _check_folder(path)
    a = np.ascontiguousarray(_check_rgba(rgba), dtype=np.float32)
    channels = {c: np.ascontiguousarray(a[..., i]) for i, c in enumerate("RGBA")}
    if depth is not None:
        z = np.ascontiguousarray(depth, dtype=np.float32)
        if z.shape != a.shape[:2]:
            raise ValueError(f"depth shape {z.shape} does not match image {a.shape[:2]}")
        channels["Z"] = z
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}

    def write(tmp):
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))

    atomic_write(path, write)


def load_exr(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(rgba float32 (H, W, 4), depth (H, W) or None) from an EXR written by save_exr."""
    import OpenEXR  # optional: only EXR files need it

    path = Path(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = {name: np.array(c.pixels, dtype=np.float32) for name, c in f.channels().items()}
    except Exception as e:  # the binding raises plain Exceptions for unreadable files
        raise NeuvolError(f"{path}: cannot read EXR ({e})") from None
    missing = [c for c in "RGBA" if c not in ch]
    if missing:
        raise NeuvolError(f"{path}: EXR lacks channels {', '.join(missing)}")
    rgba = np.stack([ch[c] for c in "RGBA"], axis=-1)
    return rgba, ch.get("Z")


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 transfer curve on [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def save_png(path: str | os.PathLike, rgba: np.ndarray) -> None:
    """8-bit RGBA with straight alpha (PNG has no premultiplied mode), colour sRGB-encoded."""
    from PIL import Image  # optional: only PNG/JPEG files need it (Blender's Python has none)

    path = Path(path)
    _check_folder(path)
    a = _check_rgba(rgba).astype(np.float64)
    alpha = np.clip(a[..., 3], 0.0, 1.0)
    straight = np.where(alpha[..., None] > 0, a[..., :3] / np.maximum(alpha, 1e-12)[..., None], 0.0)
    out = np.empty(a.shape, dtype=np.uint8)
    out[..., :3] = np.rint(srgb_encode(straight) * 255)
    out[..., 3] = np.rint(alpha * 255)
    atomic_write(path, lambda tmp: Image.fromarray(out, "RGBA").save(tmp, format="PNG"))


def load_png(path: str | os.PathLike) -> np.ndarray:
    """Premultiplied linear float32 (H, W, 4) from an 8-bit PNG (the inverse of save_png)."""
    from PIL import Image  # optional: only PNG/JPEG files need it (Blender's Python has none)

    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("RGBA"), dtype=np.float64) / 255.0
    except OSError as e:
        raise NeuvolError(f"{path}: cannot read PNG ({e})") from None
    rgb = srgb_decode(a[..., :3]) * a[..., 3:4]
    return np.concatenate([rgb, a[..., 3:4]], axis=-1).astype(np.float32)


def save_image(path: str | os.PathLike, rgba: np.ndarray, depth: np.ndarray | None = None) -> None:
    """By extension: .exr (with depth) or .png."""
    suffix = Path(path).suffix.lower()
    if suffix == ".exr":
        save_exr(path, rgba, depth)
    elif suffix == ".png":
        save_png(path, rgba)
    else:
        raise NeuvolError(f"{path}: output must end in .exr or .png")


def image_problem(path: str | os.PathLike, width: int, height: int) -> str | None:
    """Why `path` is not a whole image of `width` x `height` as `save_image` writes it (EXR: R, G,
    B, A and Z; PNG: RGBA), or None when it is: what a resumed frame render checks before it
    skips a frame. A file cut short (a killed writer that was not atomic, a full disk) is found
    by its own structure, before any pixel is decoded."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            cut = _exr_cut_short(path)
            if cut:
                return cut
            rgba, depth = load_exr(path)
            if depth is None:
                return "EXR lacks channel Z"
        elif suffix == ".png":
            with open(path, "rb") as f:
                f.seek(max(path.stat().st_size - 12, 0))
                if f.read() != _PNG_END:
                    return "truncated PNG (no IEND chunk at its end)"
            from PIL import Image  # optional: only PNG/JPEG files need it (Blender's Python has none)

            with Image.open(path) as im:
                if im.mode != "RGBA":
                    return f"PNG is {im.mode}, not RGBA"
            rgba = load_png(path)
        else:
            return f"not an image neuvol writes ('{path.suffix}')"
    except NeuvolError as e:
        return str(e).removeprefix(f"{path}: ")
    except (OSError, SyntaxError, ValueError) as e:  # PIL's errors for a damaged file
        return f"unreadable ({' '.join(str(e).split()) or type(e).__name__})"
    if rgba.shape[:2] != (height, width):
        return f"{rgba.shape[1]}x{rgba.shape[0]}, not {width}x{height}"
    return None


_PNG_END = b"\0\0\0\0IEND\xaeB`\x82"  # the IEND chunk: length 0, type, CRC
_EXR_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}  # by compression


def _exr_cut_short(path: Path) -> str | None:
    """Why a single-part scanline EXR is incomplete (a chunk offset not filled in, or the last
    chunk not ending at the end of the file), else None; other EXR kinds are left to the reader.
    OpenEXR itself prints warnings on stdout for such files, which would spoil `--json`."""
    data = path.read_bytes()
    if len(data) < 8 or data[:4] != b"v/1\x01":
        return "not an EXR file"
    if int.from_bytes(data[4:8], "little") & 0x1A00:  # tiled, deep or multi-part
        return None
    pos, attrs = 8, {}
    try:
        while data[pos] != 0:
            name_end = data.index(b"\0", pos)
            type_end = data.index(b"\0", name_end + 1)
            (size,) = struct.unpack_from("<i", data, type_end + 1)
            attrs[data[pos:name_end]] = data[type_end + 5:type_end + 5 + size]
            pos = type_end + 5 + size
        pos += 1
        _, y_min, _, y_max = struct.unpack("<4i", attrs[b"dataWindow"])
        lines = _EXR_LINES_PER_CHUNK.get(attrs[b"compression"][0])
    except (IndexError, ValueError, KeyError, struct.error):
        return "truncated EXR (its header is incomplete)"
    if lines is None:
        return None
    chunks = -(-(y_max - y_min + 1) // lines)
    table_end = pos + 8 * chunks
    if chunks < 1 or len(data) < table_end:
        return "truncated EXR (its chunk table is incomplete)"
    offsets = struct.unpack_from(f"<{chunks}Q", data, pos)
    last = max(offsets)
    if min(offsets) < table_end or last + 8 > len(data):
        return "truncated EXR (chunks missing)"
    (size,) = struct.unpack_from("<i", data, last + 4)
    if last + 8 + size != len(data):
        return f"truncated EXR ({len(data)} bytes; its last chunk ends at byte {last + 8 + size})"
    return None
