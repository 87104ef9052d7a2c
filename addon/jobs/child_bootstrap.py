"""The first code a process the add-on starts in another Python runs (training, and the Training
Python check): it makes the extension importable there and runs one of its modules.

Run by path, never imported: `python child_bootstrap.py ROOT PACKAGE MODULE HANDED ARGS...`
runs `<PACKAGE>.<MODULE>` (e.g. the command line, `core.cli`) as `__main__` with ARGS, the
package loaded from the extension's directory ROOT under the SAME dotted name it has in
Blender (bl_ext.<repo>.neuvol): numba's on-disk kernel cache next to the sources pickles
references to that module name, so a process that imported it as plain `neuvol` failed to load a
cache Blender had written ("No module named 'bl_ext'") and shares it correctly this way.
HANDED (JSON) maps top-level module names (numba, llvmlite, constriction) to the folders
Blender imports them from (the extension's bundled wheels): a finder placed after the process's
own ones resolves exactly those names there, so it gets what it lacks and nothing else of
Blender's environment. Only the standard library is used: this runs before the package exists.
"""
import importlib.abc
import importlib.machinery
import importlib.util
import json
import runpy
import sys
import types
from pathlib import Path


class Handed(importlib.abc.MetaPathFinder):
    """Finds the handed modules in their folders, after every other finder had its turn."""

    def __init__(self, handed: dict[str, str]):
        self.handed = handed

    def find_spec(self, fullname, path=None, target=None):
        if path is None and fullname in self.handed:
            return importlib.machinery.PathFinder.find_spec(fullname, [self.handed[fullname]])
        return None


def load_package(root: str, name: str) -> types.ModuleType:
    """The package at `root` imported as `name`, with empty parent packages made up for it."""
    parts = name.split(".")
    for i in range(1, len(parts)):
        parent = ".".join(parts[:i])
        if parent not in sys.modules:
            stub = types.ModuleType(parent)
            stub.__path__ = []
            sys.modules[parent] = stub
    spec = importlib.util.spec_from_file_location(name, str(Path(root) / "__init__.py"),
                                                  submodule_search_locations=[root])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    spec.loader.exec_module(package)
    return package


def main(argv: list[str]) -> None:
    root, name, module, handed = argv[0], argv[1], argv[2], json.loads(argv[3])
    # Python put this file's folder first on sys.path: its neighbours must not shadow real modules.
    if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
        del sys.path[0]
    sys.meta_path.append(Handed(handed))
    load_package(root, name)
    sys.argv = ["neuvol", *argv[4:]]
    runpy.run_module(f"{name}.{module}", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
