"""The rule every command checks before any work: none of the files it writes is one of its inputs.

``--overwrite`` means "replace my earlier output", never "replace an input". Each file a command will write is
compared with each of its inputs after resolving symlinks (and, for files that exist, by identity, so a hard
link counts too). An input folder protects every file under it (the images of ``--image-path``); a *sealed*
input folder, read as a whole (a COLMAP model), takes no new file either: a ``.bin`` written beside a
``.txt`` model would become the model pycolmap reads from that folder.

It lives here because the evaluator imports nothing of ``xrefine_sfm``, which builds on the evaluator: every
command of both uses this one module. ``error`` is the caller's error type (``XRefineError`` in xrefine-sfm).
``write_atomically`` writes the small result files (``--json``, ``--report``) that come last.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterable
from pathlib import Path

from .errors import EvalError

# (flag, path) pairs: the command-line option a path came from names it in messages; None paths are skipped.
Named = Iterable[tuple[str, "str | os.PathLike | None"]]


def check_outputs(
    outputs: Named,
    inputs: Named = (),
    *,
    sealed: Named = (),
    overwrite: bool = False,
    replaceable: Collection[str] = (),
    created: Collection[str] = (),
    error: type[Exception] = EvalError,
) -> None:
    """Refuse, with one line naming the file, an output that is an input, a file under an input folder, a
    path in a ``sealed`` folder, the same file as another output, a folder, an existing file without
    ``overwrite`` (outputs of the flags in ``replaceable`` are replaced without it, as the official ETH3D
    program does with its clouds), or a file whose folder is missing (unless the command creates the folders
    of the flags in ``created``) or cannot be written."""
    sources = _named(inputs)
    closed = _named(sealed)
    seen: dict[str, str] = {}
    for flag, path in _named(outputs):
        real = os.path.realpath(path)
        for source_flag, source in sources + closed:
            if _same(path, real, source):
                raise error(
                    f"{path}: is the {source_flag} input; inputs are never written "
                    "(--overwrite replaces only an earlier output)"
                )
            if source.is_dir() and path.exists() and _inside(real, source):
                raise error(
                    f"{path}: is a file of the {source_flag} folder {source}; inputs are never written"
                )
        for source_flag, folder in closed:
            if _inside(real, folder):
                raise error(
                    f"{path}: lies in the {source_flag} folder {folder}, which is read as a whole; write "
                    "the outputs to another folder"
                )
        if real in seen:
            raise error(f"{path}: is both {seen[real]} and {flag}; give each output its own name")
        seen[real] = flag
        if path.is_dir():
            raise error(f"{path}: {flag} is a folder; name the file to write")
        if (path.exists() or path.is_symlink()) and not overwrite and flag not in replaceable:
            raise error(f"{path}: already exists; pass --overwrite to replace it, or choose another name")
        _check_folder(path, flag, flag in created, error)


def _named(paths: Named) -> list[tuple[str, Path]]:
    return [(flag, Path(path).expanduser()) for flag, path in paths if path is not None and str(path) != ""]


def _same(path: Path, real: str, source: Path) -> bool:
    if real == os.path.realpath(source):
        return True
    try:
        return path.exists() and source.exists() and os.path.samefile(path, source)
    except OSError:
        return False


def _inside(real: str, folder: Path) -> bool:
    return Path(real).is_relative_to(os.path.realpath(folder))


def _check_folder(path: Path, flag: str, create: bool, error: type[Exception]) -> None:
    """The folder that will hold ``path`` (its nearest existing one, where the command creates the rest)."""
    folder = next(p for p in path.parents if p.exists() or p.is_symlink())
    if folder != path.parent and not create:
        raise error(f"{path}: the {flag} folder {path.parent} does not exist")
    if not folder.is_dir():
        raise error(f"{path}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise error(f"{path}: cannot write in the folder {folder} (no permission)")


def write_atomically(path: Path, text: str) -> None:
    """``path`` holds its old content or all of ``text``, whenever the process is stopped (a JSON result
    or report written last must not be left half-written)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
