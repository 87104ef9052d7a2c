"""Transfer functions: normalised density -> RGBA, as a piecewise-linear curve and its 1D texture.

The renderer only ever reads the texture (docs/rendering.md §4), because that is what the CUDA
kernel reads too; the control points are the editable, storable form.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import NeuvolError
from ..util.atomic import atomic_write_bytes

TF_FORMAT = "neuvol-tf"
TF_VERSION = 1
DEFAULT_RESOLUTION = 256
PRESET_DIR = Path(__file__).with_name("tf_presets")


@dataclass
class TransferFunction:
    """points: (K, 5) float rows [x, r, g, b, a], x strictly increasing, all in [0, 1].

    opacity_scale multiplies alpha (the opacity of one 1-voxel step) before opacity correction.
    """

    points: np.ndarray
    opacity_scale: float = 1.0
    resolution: int = DEFAULT_RESOLUTION
    name: str = ""

    def __post_init__(self) -> None:
        where = self.name or "transfer function"
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 5 or p.shape[0] < 2:
            raise NeuvolError(f"{where}: points must be at least 2 rows of [x, r, g, b, a], got shape {p.shape}")
        if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
            raise NeuvolError(f"{where}: control point values must be finite and in [0, 1]")
        if np.any(np.diff(p[:, 0]) <= 0):
            raise NeuvolError(f"{where}: control point positions must be strictly increasing")
        if not np.isfinite(self.opacity_scale) or self.opacity_scale < 0:
            raise NeuvolError(f"{where}: opacity_scale must be a finite number >= 0, got {self.opacity_scale}")
        if self.resolution < 2:
            raise NeuvolError(f"{where}: texture resolution must be at least 2, got {self.resolution}")
        self.points = p
        self.opacity_scale = float(self.opacity_scale)

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """The exact piecewise-linear curve at x (constant beyond the end points): (..., 4)."""
        x = np.asarray(x, dtype=np.float64)
        p = self.points
        return np.stack([np.interp(x, p[:, 0], p[:, 1 + c]) for c in range(4)], axis=-1)

    def texture(self) -> np.ndarray:
        """float32 (R, 4); texel i is the curve at (i + 0.5) / R, like a CUDA texture's centres."""
        r = self.resolution
        return self.evaluate((np.arange(r) + 0.5) / r).astype(np.float32)

    def to_dict(self) -> dict:
        return {"format": TF_FORMAT, "version": TF_VERSION, "opacity_scale": self.opacity_scale,
                "points": [[float(v) for v in row] for row in self.points]}

    @classmethod
    def from_dict(cls, d: object, where: str = "transfer function") -> "TransferFunction":
        if not isinstance(d, dict):
            raise NeuvolError(f"{where}: expected a JSON object")
        if d.get("format") != TF_FORMAT:
            raise NeuvolError(f"{where}: not a neuvol transfer function (format must be {TF_FORMAT!r})")
        if d.get("version") != TF_VERSION:
            raise NeuvolError(f"{where}: unsupported transfer function version {d.get('version')!r}")
        unknown = set(d) - {"format", "version", "opacity_scale", "points"}
        if unknown:
            raise NeuvolError(f"{where}: unknown fields {', '.join(sorted(unknown))}")
        if "points" not in d:
            raise NeuvolError(f"{where}: missing 'points'")
        scale = d.get("opacity_scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise NeuvolError(f"{where}: opacity_scale must be a number")
        try:
            points = np.array(d["points"], dtype=np.float64)
        except (TypeError, ValueError):
            raise NeuvolError(f"{where}: points must be a list of [x, r, g, b, a] numbers") from None
        return cls(points, float(scale), name=where)


def save_tf(path: str | os.PathLike, tf: TransferFunction) -> None:
    """Write the JSON form (atomically)."""
    atomic_write_bytes(path, (json.dumps(tf.to_dict(), indent=1) + "\n").encode("utf-8"))


def load_tf(path: str | os.PathLike) -> TransferFunction:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise NeuvolError(f"{path}: cannot read transfer function ({e.strerror})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise NeuvolError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    return TransferFunction.from_dict(d, where=str(path))


def presets() -> dict[str, Path]:
    """The shipped presets (core/render/tf_presets/): name -> file, what `--tf NAME` takes."""
    return {p.stem: p for p in sorted(PRESET_DIR.glob("*.json"))}


def resolve_tf(spec: str) -> TransferFunction:
    """A preset name ("bone") or a path to a JSON file."""
    preset = PRESET_DIR / f"{spec}.json"
    if os.sep not in spec and "/" not in spec and preset.is_file():
        tf = load_tf(preset)
        tf.name = spec
        return tf
    if Path(spec).is_file():
        return load_tf(spec)
    raise NeuvolError(f"{spec}: no such transfer function file or preset (presets: {', '.join(presets())})")


def lookup(texture: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear, clamp-addressed texture fetch at normalised densities v: (N,) -> (N, 4)."""
    r = texture.shape[0]
    c = np.asarray(v, dtype=np.float32) * np.float32(r) - np.float32(0.5)
    np.clip(c, 0, r - 1, out=c)
    i = np.minimum(np.floor(c), r - 2)
    f = (c - i)[:, None]
    i = i.astype(np.intp)
    t0 = texture[i]
    return t0 + f * (texture[i + 1] - t0)


def max_alpha_over(texture: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Upper bound of the texture's alpha for densities in [lo, hi] (elementwise arrays).

    Linear filtering at coordinate c mixes texels floor(c) and floor(c) + 1, so the texels from
    floor(c_lo) to ceil(c_hi) bound every lookup in the interval. Brick grids hold few distinct
    (lo, hi) pairs (they are uint8), so each distinct texel window is reduced once.
    """
    r = texture.shape[0]
    a = texture[:, 3]
    c_lo = np.clip(np.asarray(lo, dtype=np.float64) * r - 0.5, 0, r - 1)
    c_hi = np.clip(np.asarray(hi, dtype=np.float64) * r - 0.5, 0, r - 1)
    i_lo = np.floor(c_lo).astype(np.intp)
    i_hi = np.ceil(c_hi).astype(np.intp)
    pairs, inverse = np.unique(np.stack([i_lo.ravel(), i_hi.ravel()], axis=1), axis=0, return_inverse=True)
    maxima = np.array([a[s:e + 1].max() for s, e in pairs], dtype=np.float32)
    return maxima[inverse.ravel()].reshape(i_lo.shape)
