"""The engine's dependencies run one way: nothing it imports imports it back, not even lazily.

An import cycle through ``refinement.engine`` (``passes`` once imported it for a type) makes every module
below it depend on the whole job; a new kind of pass must be able to sit next to ``passes`` without it.
Only reading the sources catches an import inside a function or an ``if TYPE_CHECKING`` block.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import xrefine_sfm

PACKAGE = Path(xrefine_sfm.__file__).parent
ENGINE = "xrefine_sfm.refinement.engine"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if path.name == "__init__.py" else parts)


def _package_imports() -> dict[str, set[str]]:
    """Each module of the package -> the package's modules it imports anywhere in its source."""
    paths = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph = {}
    for module, path in paths.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
                names |= {base} | {f"{base}.{alias.name}" for alias in node.names}
            elif isinstance(node, ast.Import):
                names |= {alias.name for alias in node.names}
        graph[module] = names & paths.keys()
    return graph


def _reachable(graph: dict[str, set[str]], start: set[str], skip: set[str]) -> set[str]:
    seen, todo = set(), list(start - skip)
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo += list(graph[module] - skip - seen)
    return seen


def test_nothing_the_engine_imports_imports_the_engine():
    graph = _package_imports()
    assert "xrefine_sfm.refinement.passes" in graph[ENGINE]  # the graph sees the engine's imports
    # The package root is everyone's (XRefineError, logger); its lazy refine_database is the entry point.
    below = _reachable(graph, graph[ENGINE], skip={"xrefine_sfm"})
    back = sorted(module for module in below if ENGINE in graph[module])
    assert back == []
