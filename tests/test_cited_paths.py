"""Comments that stay true: every repository path and every module of core and addon that the
code's comments and the docs cite must exist, so a move or a rename that leaves a stale
reference behind fails here instead of misleading the next reader.

Read are the comments and docstrings of the Python files, the comments of the CUDA, C++ and GLSL
sources, and the whole text of the docs and other files (code's own string literals are checked by
running it). Cited are: paths under a top-level folder of the repository (`core/train/trainer.py`,
`docs/training.md#anchor`, `cuda/*.cu`, `core/asset/format.py:Asset`, `core/train/events.Phase`),
dotted modules (`core.render.camera`, `neuvol.core.asset.format.load_asset`, where a trailing
name must be defined at the top of that module), and bare file names (`conftest.py`), which
must sit in the citing file's own folder. Placeholders (`<benchmark>`, `{name}`, `NAME_XxYxZ`)
and frame patterns are not paths; `../shared/...` is checked where ../shared is present.
"""
from __future__ import annotations

import ast
import functools
import io
import re
import subprocess
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP = ("core", "addon", "cuda", "cuda_emulator", "glsl", "docs", "tests", "tools", "benchmarks", "examples", ".ci")
TEXT = {".py", ".md", ".toml", ".sh", ".cu", ".cuh", ".glsl", ".frag", ".vert", ".hpp", ".cpp", ".txt", ""}
PATH = re.compile(r"(?<![\w./\\-])((?:%s)/[\w./*#%%:-]*[\w*/])" % "|".join(re.escape(t) for t in TOP))
DOTTED = re.compile(r"(?<![\w./-])((?:neuvol\.)?(?:core|addon)(?:\.[A-Za-z_]\w*)+)")
BARE = re.compile(r"(?<![\w./-])([a-z_][a-z0-9_]*\.(?:py|md|cu|cuh|glsl))(?![\w/])")
SHARED = re.compile(r"\.\./shared/[\w./#%-]*[\w/#]")
PLACEHOLDER = re.compile(r"[<>{}]|#{2,}|%0?\d*d|[A-Z]{4,}")
C_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    files = [ROOT / f for f in out.split("\0") if f]
    return [f for f in files if f.is_file() and f.suffix in TEXT and "golden" not in f.parts
            and not (f.parts[len(ROOT.parts)] == "benchmarks" and "results" in f.parts and f.suffix != ".md")]


@functools.cache
def _top_names(module_file: Path) -> frozenset[str]:
    """Names defined at the top of a module (functions, classes, assignments, imports)."""
    tree = ast.parse(module_file.read_text())
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return frozenset(names)


def _module_file(parts: list[str]) -> Path | None:
    base = ROOT.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _symbol_ok(module_file: Path, name: str) -> bool:
    return name in _top_names(module_file) or (module_file.name == "__init__.py"
                                               and _module_file([*module_file.parent.relative_to(ROOT).parts, name]))


def path_problem(text: str) -> str | None:
    """Why the cited repository path `text` does not exist, or None."""
    path = text.split("#", 1)[0].rstrip("/.:")
    if not path or PLACEHOLDER.search(path):
        return None
    path, _, symbol = path.partition(":")
    symbol = symbol.lstrip(":")  # a pytest node: path::test_name
    if "*" in path:
        return None if list(ROOT.glob(path)) else "matches no file"
    if (ROOT / path).exists():
        if symbol and not symbol.isdigit() and (ROOT / path).suffix == ".py" and not _symbol_ok(ROOT / path, symbol):
            return f"defines no {symbol}"
        return None
    # core/train/events.Phase: a module and a name in it
    stem, dot, name = path.rpartition(".")
    if dot and "/" not in name:
        module = _module_file(stem.split("/"))
        if module is not None:
            return None if _symbol_ok(module, name) else f"{module.relative_to(ROOT)} defines no {name}"
    return "does not exist"


def dotted_problem(text: str) -> str | None:
    parts = text.removeprefix("neuvol.").split(".")
    for n in range(len(parts), 0, -1):
        module = _module_file(parts[:n])
        if module is not None:
            rest = parts[n:]
            if not rest or _symbol_ok(module, rest[0]):
                return None
            return f"{module.relative_to(ROOT)} defines no {rest[0]}"
    return "no such module"


def _prose(f: Path) -> list[tuple[int, str]]:
    """(line number, text) of what a file says to its reader (see the module docstring)."""
    text = f.read_text(errors="replace")
    if f.suffix == ".py":
        found = []
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type == tokenize.COMMENT:
                found.append((tok.start[0], tok.string))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
                first = node.body[0]
                if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                        and isinstance(first.value.value, str):
                    found += [(first.lineno + i, line) for i, line in enumerate(first.value.value.splitlines())]
        return found
    if f.suffix in (".cu", ".cuh", ".hpp", ".cpp", ".glsl", ".frag", ".vert"):
        return [(text.count("\n", 0, m.start()) + 1 + i, line)
                for m in C_COMMENT.finditer(text) for i, line in enumerate(m.group(0).splitlines())]
    return list(enumerate(text.splitlines(), 1))


def _citations():
    for f in _tracked():
        rel = f.relative_to(ROOT)
        for lineno, line in _prose(f):
            for m in PATH.finditer(line):
                yield rel, lineno, m.group(1), path_problem(m.group(1))
            for m in DOTTED.finditer(line):
                yield rel, lineno, m.group(1), dotted_problem(m.group(1))
            for m in SHARED.finditer(line):
                if (ROOT.parent / "shared").is_dir() and not PLACEHOLDER.search(m.group(0)) \
                        and not (ROOT / m.group(0)).exists():
                    yield rel, lineno, m.group(0), "does not exist"
            for m in BARE.finditer(line):
                name = m.group(1)
                here = (f.parent / name).is_file() or (ROOT / name).is_file()
                yield rel, lineno, name, None if here else f"not in {rel.parent}/ (cite it with its folder)"


def test_every_cited_path_and_module_exists():
    stale = [f"{rel}:{lineno}: {cited}: {why}" for rel, lineno, cited, why in _citations() if why]
    assert not stale, "stale references:\n" + "\n".join(stale)


@pytest.mark.parametrize("text, ok", [
    ("core/train/trainer.py", True), ("core/trainer.py", False), ("core/render/transfer.TransferFunction", True),
    ("core/render/transfer.NoSuchThing", False), ("docs/training.md#the-rate-term", True), ("cuda/*.cu", True),
    ("cuda/*.nothing", False), ("benchmarks/results/<benchmark>/", True), ("core/asset/format.py:Asset", True),
    ("core/asset/format.py:Nope", False),
])
def test_the_path_rule_itself(text, ok):
    assert (path_problem(text) is None) == ok


@pytest.mark.parametrize("text, ok", [
    ("core.render.camera", True), ("neuvol.core.asset.format.load_asset", True), ("core.camera", False),
    ("core.backends.PointSampler", True), ("core.render.camera.Nope", False),
])
def test_the_module_rule_itself(text, ok):
    assert (dotted_problem(text) is None) == ok
