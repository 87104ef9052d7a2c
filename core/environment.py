"""What this Python can do for neuvol: train (torch, CUDA), evaluate (numba), read VDB (OpenVDB),
render on the GPU (cuda-python, NVRTC, a driver) — each with the reason when it cannot.

Blender runs this in the interpreter chosen as *Training Python* before it trains there ("Check
Training Python"), so the answer comes from what that interpreter actually imports, never from
comparing paths; `neuvol check` prints the same report for the command line. Importing this
module needs nothing beyond the standard library: a missing numpy or torch is something to
report, not a crash.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import platform
import sys
from dataclasses import asdict, dataclass, field

PYTHON = (3, 11)
"""The Python the extension's bundled wheels (numba, llvmlite) are built for: Blender 4.2-5.0's."""


@dataclass
class Report:
    python: str
    executable: str
    numpy: str | None = None
    torch: str | None = None
    torch_cuda: str | None = None  # the GPU torch trains on, None for CPU only
    numba: str | None = None
    constriction: str | None = None  # the entropy coder every asset is written with
    openvdb: bool = False
    gpu_render: str | None = None  # the GPU the CUDA ray marcher would use
    problems: dict[str, str] = field(default_factory=dict)  # what -> one-line reason

    @property
    def can_train(self) -> bool:
        return not {"numpy", "torch", "numba", "constriction", "core"} & set(self.problems)

    def summary(self) -> str:
        """One line for a status bar or a preferences panel."""
        if not self.can_train:
            what, why = next((k, v) for k, v in self.problems.items() if k in ("numpy", "torch", "numba", "constriction", "core"))
            return f"cannot train: {why}"
        device = f"CUDA on {self.torch_cuda}" if self.torch_cuda else "CPU only"
        return f"Python {self.python} · torch {self.torch} ({device}) · numba {self.numba}"

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "can_train": self.can_train})

    @classmethod
    def from_json(cls, text: str) -> "Report":
        data = json.loads(text)
        data.pop("can_train", None)
        return cls(**data)


def _has_metadata(name: str) -> bool:
    """Whether the distribution's metadata is findable (a handed folder may carry only the module)."""
    try:
        importlib.metadata.version(name)
        return True
    except importlib.metadata.PackageNotFoundError:
        return False


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def report(package: str = __package__.rpartition(".")[0] or "neuvol") -> Report:
    """Try each thing the way neuvol uses it (the package's own modules, so that the bundled
    wheels a Blender training process is handed are the ones tried)."""
    r = Report(python=platform.python_version(), executable=sys.executable)

    def attempt(what: str, call):
        try:
            return call()
        except Exception as exc:  # noqa: BLE001 - any failure to import is a finding to report
            r.problems[what] = _one_line(exc)
            return None

    np = attempt("numpy", lambda: importlib.import_module("numpy"))
    if np is not None:
        r.numpy = np.__version__
    torch = attempt("torch", lambda: importlib.import_module("torch"))
    if torch is not None:
        r.torch = torch.__version__
        if attempt("torch_cuda", torch.cuda.is_available):
            r.torch_cuda = attempt("torch_cuda", lambda: torch.cuda.get_device_name(0))
    numba = attempt("numba", lambda: importlib.import_module("numba"))
    if numba is not None:
        r.numba = numba.__version__
    coder = attempt("constriction", lambda: importlib.import_module("constriction"))
    if coder is not None:
        r.constriction = importlib.metadata.version("constriction") if _has_metadata("constriction") else "present"
    if sys.version_info[:2] != PYTHON and "numba" in r.problems:
        r.problems["numba"] += (f" (this is Python {r.python}; the extension's numba is built for "
                                f"Python {PYTHON[0]}.{PYTHON[1]})")
    if r.numpy and r.torch and r.numba:
        attempt("core", lambda: (importlib.import_module(f"{package}.core.cpu_kernels.forward"),
                                 importlib.import_module(f"{package}.core.train.trainer")))
    if r.numpy:
        files = importlib.import_module(f"{package}.core.volume.files")
        r.openvdb = attempt("openvdb", files.import_openvdb) is not None
        ok_why = attempt("gpu_render", lambda: importlib.import_module(f"{package}.core.backends.cuda_driver").cuda_status())
        if ok_why is not None:
            if ok_why[0]:
                r.gpu_render = ok_why[1]
            else:
                r.problems["gpu_render"] = ok_why[1]
    return r


def describe(r: Report) -> str:
    """The report for a terminal: one line per capability, with the reason when it is missing."""
    def line(what: str, value: str | None) -> str:
        return f"  {what:12s} {value or 'no: ' + r.problems.get(what.lower().replace(' ', '_'), '?')}"

    training = (f"CUDA on {r.torch_cuda}" if r.torch_cuda else "CPU only") if r.can_train else None
    return "\n".join([
        f"Python {r.python} ({r.executable})",
        line("numpy", r.numpy), line("torch", r.torch), line("numba", r.numba),
        line("constriction", r.constriction),
        f"  {'training':12s} {training or r.summary()}",
        line("OpenVDB", "yes" if r.openvdb else None), line("GPU render", r.gpu_render),
    ])


def add_commands(sub) -> None:
    c = sub.add_parser("check", help="what this Python can do: train (torch, CUDA), evaluate, read VDB, GPU render")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=lambda args: main(["--json"] if args.json else []))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neuvol check")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    r = report()
    print(r.to_json() if args.json else describe(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
