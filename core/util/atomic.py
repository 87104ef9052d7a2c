"""Writing a file whole or not at all: the one way neuvol writes any file a user keeps.

A crash, a full disk or a bad value half-way through must never leave a broken asset, volume,
image or cache entry where a good one was. So the bytes go into a temporary file in the target's
own folder (same file system, so the rename is atomic) and `os.replace` moves it into place only
when the writer finished. The temporary file is created with mode 0666 less the umask, like
`open()` would, so the result has the permissions a user expects (`mkstemp`'s 0600 would not).
"""
from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Callable

from ..errors import NeuvolError


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> None:
    """Call `write(tmp)` to fill a temporary file beside `path`, then replace `path` with it.

    On any failure `path` keeps its old content (or stays absent) and the temporary file is gone.
    OS and library errors become a one-line `NeuvolError` naming `path`; a `NeuvolError` from the
    writer passes through, as do KeyboardInterrupt and SystemExit.
    """
    path = Path(path)
    if path.is_dir():
        raise NeuvolError(f"{path}: is a directory")
    if not path.parent.is_dir():
        raise NeuvolError(f"{path}: directory {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, Exception) and not isinstance(exc, NeuvolError):
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else " ".join(str(exc).split())
            raise NeuvolError(f"{path}: could not write ({reason or type(exc).__name__})") from exc
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """`atomic_write` for content already in memory."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))
