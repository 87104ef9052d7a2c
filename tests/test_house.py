"""The house rules of docs/architecture.md that a machine can check, so they stay true.

- Imports go one way: the modules of core/ and addon/ import each other without a circle, and
  each package imports only the packages below it in LAYERS (docs/architecture.md).
- A function-level import is for a heavy dependency a caller may not need (PyTorch, numba and the
  modules built on them, CUDA, image codecs, SciPy), never to step around a circle, and says why
  on its line or in a comment heading its group of imports.
- core/ never imports bpy.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "addon")
# Third-party modules to load only where they are used: seconds to import (torch; numba and its
# kernels), a GPU driver (cuda-python), or absent where the code also runs (torch, SciPy,
# scikit-image and Pillow in Blender's Python; OpenVDB in some Pythons, found at run time).
HEAVY = {"torch", "numba", "llvmlite", "cuda", "OpenEXR", "PIL", "skimage", "scipy", "openvdb", "pyopenvdb",
         "matplotlib"}


# Bottom to top: a package may import those before it, never one after it (addon/ sits on core/).
LAYERS = ("core.errors", "core.paths", "core.environment", "core.util", "core.volume", "core.model", "core.asset",
          "core.cpu_kernels", "core.render", "core.evaluation", "core.backends", "core.train", "core.pipeline",
          "core.cli", "core", "addon.package", "addon.compat", "addon.handlers", "addon.reporting", "addon.scene",
          "addon.jobs", "addon.render", "addon.properties", "addon.preferences", "addon.operators", "addon.ui",
          "addon")


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _resolve(module: str, node: ast.ImportFrom | ast.Import) -> list[str]:
    """The absolute names (package-relative for our modules) that an import statement loads."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level == 0:
        return [node.module]
    parts = module.split(".") if MODULES[module].name != "__init__.py" else module.split(".") + ["_"]
    base = parts[: len(parts) - node.level]
    target = ".".join(base + ([node.module] if node.module else []))
    names = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
    return names or [target]


def _imports(module: str):
    """(node, absolute target, inside a function) for every import of `module`."""
    tree = ast.parse(MODULES[module].read_text())

    def walk(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                for target in _resolve(module, child):
                    yield child, target, in_function
            yield from walk(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    yield from walk(tree, False)


def _ours(target: str) -> str | None:
    """The module of ours that `target` names (a module, or a name inside one), else None."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


@functools.cache
def _heavy(module: str) -> bool:
    """Whether importing `module` loads a HEAVY dependency at its top level, directly or through
    our own modules."""
    for node, target, in_function in _imports(module):
        if in_function or _typing_only(module, node):
            continue
        ours = _ours(target)
        if ours is None and target.split(".")[0] in HEAVY:
            return True
        if ours is not None and ours != module and _heavy(ours):
            return True
    return False


def _typing_only(module: str, node) -> bool:
    tree = ast.parse(MODULES[module].read_text())
    return any(isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test) and node in ast.walk(n)
               for n in tree.body)


def test_imports_go_one_way():
    edges = {m: {o for _, t, _ in _imports(m) if (o := _ours(t)) not in (None, m)} for m in MODULES}
    # Tarjan's strongly connected components: any component of two or more modules is a circle.
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert circles == [], circles


def _layer(module: str) -> int:
    """The index in LAYERS of the package (or top-level module) `module` belongs to."""
    parts = module.split(".")
    for n in (2, 1):
        if ".".join(parts[:n]) in LAYERS:
            return LAYERS.index(".".join(parts[:n]))
    raise AssertionError(f"{module} is in no layer of LAYERS")


def test_packages_import_downward():
    upward = [f"{m} imports {o}" for m in MODULES for _, t, _ in _imports(m)
              if (o := _ours(t)) not in (None, m) and _layer(o) > _layer(m)]
    assert upward == [], "\n".join(upward)


def test_function_level_imports_are_heavy_and_say_why():
    wrong = []
    for module, path in sorted(MODULES.items()):
        lines = path.read_text().splitlines()
        for node, target, in_function in _imports(module):
            if not in_function:
                continue
            ours = _ours(target)
            heavy = _heavy(ours) if ours is not None else target.split(".")[0] in HEAVY
            said = "#" in lines[node.lineno - 1] or _comment_above(lines, node.lineno - 1)
            if not heavy:
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno}: {target} is not heavy: import it at the top")
            elif not said:
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno}: {target}: say why it is imported here")
    assert wrong == [], "\n".join(wrong)


def _comment_above(lines: list[str], index: int) -> bool:
    """Whether a comment line heads the run of import lines that ends at lines[index]."""
    while index > 0:
        index -= 1
        text = lines[index].strip()
        if text.startswith("#"):
            return True
        if not text.startswith(("import ", "from ")):
            return False
    return False


def test_core_never_imports_bpy():
    found = [f"{m}: {t}" for m in MODULES if m.startswith("core") for _, t, _ in _imports(m)
             if t.split(".")[0] in ("bpy", "gpu", "gpu_extras", "mathutils", "bpy_extras")]
    assert found == []
