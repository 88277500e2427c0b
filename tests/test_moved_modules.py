"""The flat package's module names keep working: each is the moved module itself, and says where it went."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

import xrefine_sfm
from xrefine_sfm._moved import MOVED


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the warning itself: test_an_outside_import_warns
@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_name_is_the_new_module(old):
    module = importlib.import_module(old)
    assert module is importlib.import_module(MOVED[old])
    assert module.__name__ == module.__spec__.name == MOVED[old]  # the module keeps its own identity
    assert sys.modules[old] is module


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_from_import_and_monkeypatch_reach_one_module(monkeypatch):
    from xrefine_sfm.colmap import database
    from xrefine_sfm.database import open_checked

    assert open_checked is database.open_checked
    monkeypatch.setattr("xrefine_sfm.database.open_checked", "patched")
    assert database.open_checked == "patched"


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_weights_name_is_the_module_not_the_data_folder():
    # xrefine_sfm/weights/ holds the shipped files; without the finder it imports as a namespace package.
    import xrefine_sfm.weights

    assert callable(xrefine_sfm.weights.shipped_weights)
    assert xrefine_sfm.weights.shipped_weights()  # the data folder is still found from the new place


def _imports_in_fresh_process(code: str) -> list[dict]:
    """The warnings ``code`` raises in a new interpreter (nothing imported before, no filters)."""
    script = (
        "import json, warnings\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        + "".join(f"    {line}\n" for line in code.splitlines())
        + "print(json.dumps([{'category': w.category.__name__, 'message': str(w.message), "
        "'filename': w.filename} for w in caught]))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return json.loads(result.stdout.splitlines()[-1])


def test_an_outside_import_warns_with_the_new_path():
    caught = _imports_in_fresh_process("import xrefine_sfm\nfrom xrefine_sfm.triangulate import main")
    assert [(w["category"], w["message"]) for w in caught] == [
        ("DeprecationWarning", "xrefine_sfm.triangulate is deprecated: import xrefine_sfm.sfm.triangulation")
    ]
    assert caught[0]["filename"] == "<string>"  # points at the importing line, not at the import machinery


def test_the_package_itself_imports_no_deprecated_name():
    """The finder keeps internal imports of old names silent, so only reading the sources can catch one."""
    package = Path(xrefine_sfm.__file__).parent
    found = []
    for path in package.rglob("*.py"):
        module = ".".join(path.relative_to(package.parent).with_suffix("").parts)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = importlib.util.resolve_name(
                    "." * node.level + (node.module or ""),
                    module.rpartition(".")[0] if path.name != "__init__.py" else module,
                )
                names = [base] + [f"{base}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            found += [(module, name) for name in names if name in MOVED]
    assert found == []


def test_new_names_do_not_warn():
    caught = _imports_in_fresh_process(
        "import xrefine_sfm.sfm.triangulation\nimport xrefine_sfm.colmap.database"
    )
    assert caught == []
