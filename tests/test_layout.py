"""The package layout's rules that code review would otherwise have to remember."""

from __future__ import annotations

from pathlib import Path

import xrefine_sfm

PACKAGE = Path(xrefine_sfm.__file__).parent


def test_only_colmap_opens_databases_with_pycolmap():
    # pycolmap writes to every file it opens: one opener (colmap.database.open_database) keeps it off the
    # user's files, so no other module may call pycolmap's own.
    openers = sorted(
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if "Database.open(" in path.read_text() and path.parent.name != "colmap"
    )
    assert openers == []
