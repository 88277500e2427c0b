"""Old module paths of the flat package kept importable: ``xrefine_sfm.OLD`` is the module at its new path.

One table and one meta-path finder instead of a shim file per module. Importing an old name imports the new
module and registers the same module object under the old name too, so monkeypatching either name patches
one module. An import from outside the package warns with a DeprecationWarning that names the new path;
imports from inside the package do not (the package itself uses only the new names).
The check is explicit (not Python's default hiding of DeprecationWarnings outside ``__main__``) since
pytest and ``-W default`` show every DeprecationWarning, wherever it comes from.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import FrameType, ModuleType

PACKAGE = __name__.rpartition(".")[0]

# Old name -> new name, both absolute: the deprecated names that users' code may still import.
MOVED: dict[str, str] = {
    f"{PACKAGE}.{old}": f"{PACKAGE}.{new}"
    for old, new in {
        "model": "network.model",
        "weights": "network.weights",
        "patches": "network.patches",
        "images": "network.images",
        "database": "colmap.database",
        "atomic": "colmap.atomic",
        "hloc_io": "colmap.hloc_files",
        "tracks": "refinement.tracks",
        "patch_store": "refinement.patch_store",
        "refine_hloc": "refinement.hloc",
        "refine_model": "refinement.along_reconstruction",
        "features": "sfm.features",
        "matching": "sfm.matching",
        "triangulate": "sfm.triangulation",
        "hloc_triangulation": "sfm.hloc_triangulation",
        "model_tracks": "sfm.reconstruction_tracks",
        "training.cli": "cli.train",
        "refine": "refinement.engine",
        "report": "refinement.report",
        "inference": "network.inference",
        "refine_cli": "cli.refine",
        "eth3d.cli": "eth3d.benchmark",
    }.items()
}


class _AliasLoader(importlib.abc.Loader):
    """Hands the import system the already imported new module instead of executing anything."""

    def __init__(self, module: ModuleType):
        self.module, self.own_spec = module, module.__spec__

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return self.module

    def exec_module(self, module: ModuleType) -> None:
        module.__spec__ = self.own_spec  # the import system set the alias's spec; the module keeps its own


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old names of ``MOVED`` (and nothing else). It goes first on ``sys.meta_path``: the path
    finder would find the data folder ``xrefine_sfm/weights/`` as a namespace package for
    ``xrefine_sfm.weights``."""

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        new_name = MOVED.get(fullname)
        if new_name is None:
            return None
        importer, stacklevel = _importer(sys._getframe())
        if importer is not None and importer != PACKAGE and not importer.startswith(PACKAGE + "."):
            warnings.warn(f"{fullname} is deprecated: import {new_name}", DeprecationWarning, stacklevel)
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(importlib.import_module(new_name)))


def _importer(frame: FrameType) -> tuple[str | None, int]:
    """The module name of the code whose import reached ``find_spec`` (whose frame is ``frame``), and the
    ``stacklevel`` that points ``warnings.warn`` there. The frozen import machinery is skipped, as
    ``warnings.warn`` itself skips it when counting; ``importlib.import_module`` is counted, and passed."""
    stacklevel, frame = 1, frame.f_back
    while frame is not None:
        if not _is_bootstrap(frame):
            stacklevel += 1
            name = frame.f_globals.get("__name__", "")
            if not name.startswith("importlib"):
                return name, stacklevel
        frame = frame.f_back
    return None, 1


def _is_bootstrap(frame: FrameType) -> bool:
    filename = frame.f_code.co_filename
    return "importlib" in filename and "_bootstrap" in filename  # as the warnings module tells them apart


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (once)."""
    if not any(isinstance(finder, MovedModuleFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, MovedModuleFinder())
