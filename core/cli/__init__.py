"""The `neuvol` command line: `neuvol COMMAND ...`, `python -m neuvol.core.cli COMMAND ...` and
`torchrun ... -m neuvol.core.cli compress ...` all run `main`. The commands live in
`commands.py` (compress, info, decode, evaluate), `render.py` (render, compare-render) and
`cuda.py` (cuda-check); `neuvol check` is `core/environment.py`'s."""
from .commands import build_parser, main

__all__ = ["build_parser", "main"]
