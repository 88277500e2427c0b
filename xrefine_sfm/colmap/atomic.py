"""Changing a database file so that a process killed at any moment leaves the old file or the complete new one.

All work happens on a private copy in the target's folder (same filesystem, so ``os.replace`` is atomic):
1. before any work, refuse targets that cannot be written or must not be (``DatabaseUpdate()``: an existing
   ``--output`` without ``overwrite``, a folder, SQLite's side-file names, an input (``eval_eth3d.outputs``),
   a read-only file);
2. check the user's database (``PRAGMA quick_check``) and lock it: in place, the SQLite write lock (no other
   process can commit a change that the replacement would lose); with ``--output``, only a read-only
   snapshot; remove working copies that runs which ended (killed) left in the target's folder;
3. copy it with SQLite's backup API into ``.NAME.PID.XXXX.xrefine-tmp`` next to the target;
4. the caller reads and writes that copy with ``sqlite3`` only (``colmap.database_stream``,
   ``write_keypoints``): pycolmap would bring an older COLMAP's database (3.8) to COLMAP 4's schema, so the
   file committed keeps the input's schema because pycolmap never opens it;
5. ``commit``: record the run in the copy, give it the input's journal mode, flush it to disk, check that
   nobody else has the database open or replaced it meanwhile, hard-link the original to ``NAME.bak`` (or
   ``NAME.bak.1``, ... : an existing backup is never replaced), then ``os.replace`` the copy onto the file
   (the file a symlink points to, so the link stays a link).
On any error before ``commit`` the copy is deleted and the user's file was never written.

A large database is refined in place without that copy (``write="rows"``, or ``"auto"`` above
``COPY_LIMIT_BYTES``): its keypoints rows change in one SQLite transaction, the rows replaced kept in
``NAME.keypoints.bak`` (``keypoints_rows``), at the cost of the keypoints, not of the descriptors. Steps 1, 2
and the refusals stay; the run reads the database itself under its write lock (nobody commits meanwhile), and
``write`` replaces the rows in one exclusive transaction unless another process has the file open.
"""

from __future__ import annotations

import glob
import itertools
import json
import os
import re
import shutil
import sqlite3
import tempfile
from collections.abc import Iterable
from pathlib import Path

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from .database import (
    check_integrity,
    finish_copy,
    open_checked,
    read_runs,
    snapshot,
)
from .keypoints_rows import (
    BACKUP,
    REFINED,
    KeypointsChange,
    KeypointsFile,
    changed_rows,
    check_same_images,
    lock_exclusively,
    open_locked,
    others_have_open,
    read_keypoints_file,
    record_run,
    refined_run,
    replace_rows,
    restore_backup,
    stored_change,
)

TMP_SUFFIX = ".xrefine-tmp"
BACKUP_SUFFIX = ".bak"
ROWS_BACKUP_SUFFIX = ".keypoints.bak"  # the rows a run in place replaced (``write="rows"``)
REFINED_ROWS_SUFFIX = ".refined-keypoints"  # the rows of a run that found the database busy
# How a run in place writes: name -> what it does (``--write``).
WRITE_MODES = {
    "auto": "copy for a database file up to 1 GiB, rows above",
    "copy": "refine a private copy of the whole file and replace the database with it; the original "
    "file kept as NAME.bak (disk: the database's size)",
    "rows": "replace the refined keypoints rows in the database itself in one SQLite transaction; the "
    "x, y replaced kept in NAME.keypoints.bak (restore: xrefine-sfm restore-keypoints); disk: about "
    "1.4x the keypoints, whatever the descriptors",
}
COPY_LIMIT_BYTES = 1 << 30  # ``auto``: copying 1 GiB takes seconds; descriptors make larger files
SIDE_SUFFIXES = ("-wal", "-shm", "-journal")  # SQLite's files beside a database, deleted or replayed on open
# The end of a working copy's name after ".NAME": the process that made it, mkstemp's letters (no dots).
_WORK_NAME = re.compile(r"\.(\d+)\.[a-z0-9_]+" + re.escape(TMP_SUFFIX) + r"(-wal|-shm|-journal)?$")


class DatabaseUpdate:
    """``update = DatabaseUpdate(db, output)`` refuses impossible targets at once (before the caller's heavy
    work); ``with update:`` read and write ``update.work_path`` with ``sqlite3`` only (never pycolmap, which
    changes an older schema), then ``update.commit(run)``.

    ``scratch`` (a dry run): the copy goes to the system's temporary folder and cannot be committed.
    ``overwrite``: an existing ``output`` may be replaced. ``update.runs`` are the refinements recorded in the
    database (read under the lock, before the copy). ``write``: how a run in place (or a dry run) works
    (``WRITE_MODES``); with ``rows``, ``work_path`` is the database itself (read it, never write it) and
    ``write`` is the one way to change it.
    """

    def __init__(
        self,
        database: Path,
        output: Path | None = None,
        backup: bool = True,
        scratch: bool = False,
        overwrite: bool = False,
        write: str = "auto",
    ):
        self.database = Path(database)
        self.output = Path(output) if output is not None else None
        self.backup = backup and self.output is None
        self.scratch = scratch
        self.in_place = self.output is None and not scratch
        self.work_path: Path | None = None
        self.backup_path: Path | None = None
        self.kept_path: Path | None = (
            None  # where the refined copy stayed when the database could not be replaced
        )
        self.runs: list[dict] = []
        self._lock: sqlite3.Connection | None = None
        self._wal = False
        self._identity: tuple[int, int] | None = None
        self._done = False
        self.overwrite = overwrite
        if write not in WRITE_MODES:
            raise XRefineError(f"--write {write}: choose from {', '.join(WRITE_MODES)}")
        if self.output is not None:
            check_output(self.output, self.database, overwrite)
        elif self.in_place and self.database.is_file():
            check_in_place(self.database)
        self.rows = self.output is None and _writes_rows(self.database, write, self.in_place)

    @property
    def target(self) -> Path:
        """The file that ``commit`` replaces: ``output``, or the database itself (not a symlink to it)."""
        return self.output if self.output is not None else Path(os.path.realpath(self.database))

    def __enter__(self) -> DatabaseUpdate:
        for target in {self.target, Path(os.path.realpath(self.database))}:  # (a dry run's too)
            if os.access(target.parent, os.W_OK | os.X_OK):
                remove_stale_copies(target)
        before = _identity(self.database)
        writable = self.in_place or (self.rows and _can_write(self.database))
        connection = open_checked(self.database, writable=writable)
        try:
            check_integrity(connection, self.database)
            self.runs = read_runs(connection)
            # Asked of the connection: opening and closing the file (the header's mode bytes) would drop
            # every POSIX lock this process holds on it, the write lock just taken included.
            self._wal = connection.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"
            self._identity = _identity(self.database)
            if self._identity != before:
                raise XRefineError(
                    f"{self.database}: was replaced while being opened (by another refinement "
                    "finishing?); run again"
                )
            if self.in_place or self.rows:
                self._lock = connection  # kept until the commit: nobody else commits meanwhile
            self.work_path = Path(os.path.realpath(self.database)) if self.rows else self._copy(connection)
            if not self._lock:
                connection.close()
        except BaseException:
            connection.close()
            self._lock = None
            self._remove_copy()
            raise
        return self

    def _copy(self, connection: sqlite3.Connection) -> Path:
        """A private copy of the database, next to the target (in the temporary folder for a dry run)."""
        path = _new_work_path(None if self.scratch else self.target.parent, self.target.name)
        set_new_file_mode(path)
        if self.in_place:
            # Through a second (reading) connection of the same library: SQLite's backup cannot read from
            # the connection that holds the write lock. A plain one: ``open_checked`` reads the file's
            # header, and closing a descriptor of the file would drop the write lock (POSIX locks).
            reader = sqlite3.connect(f"{self.database.resolve().as_uri()}?mode=ro", uri=True)
            try:
                snapshot(reader, path)
            finally:
                reader.close()
        else:
            snapshot(connection, path)
        return path

    def write(self, image_ids: Iterable[int], change: KeypointsChange, run: dict) -> None:
        """Replace the keypoints of ``image_ids`` by ``change(image_id, stored keypoints)`` (one image in
        memory at a time) and record ``run``, atomically: in the copy, then ``commit``; with ``rows``, in one
        transaction on the database. Refuses, keeping the result, when another process has it open."""
        if not self.rows:
            _replace_in_copy(self.work_path, image_ids, change)
            self.commit(run)
            return
        if self.scratch or self._lock is None:
            raise RuntimeError("a scratch update cannot be committed")
        if _identity(self.database) != self._identity:
            self._keep_rows(image_ids, change, run, _REPLACED)
        if others_have_open(self.database) or not lock_exclusively(self._lock):
            self._keep_rows(image_ids, change, run, _BUSY_ROWS)
        self.backup_path = replace_in_transaction(
            self._lock, self.target, image_ids, change, run, self.backup
        )
        self._release()
        self._done = True

    def _keep_rows(self, image_ids: Iterable[int], change: KeypointsChange, run: dict, why: str) -> None:
        """Stop, keeping the refined rows in ``NAME.refined-keypoints`` (with ``run``), the database as it was."""
        if self._lock.in_transaction:
            self._lock.rollback()
        names = dict(self._lock.execute("SELECT image_id, name FROM images"))
        staging = _new_work_path(self.target.parent, f"{self.target.name}{REFINED_ROWS_SUFFIX}")
        kept = KeypointsFile.create(staging, REFINED, self.target)
        try:
            for image_id, _, kps in changed_rows(self._lock, image_ids, change):
                kept.add(image_id, names[image_id], *kps.shape, kps.tobytes())
            kept.set(run=json.dumps(run))
        finally:
            kept.close()
            self._release()
        self.kept_path = _place(
            staging, Path(f"{self.target}{REFINED_ROWS_SUFFIX}"), replace=False, number=True
        )
        self._done = True
        raise XRefineError(
            f"{self.database}: {why}; the refined keypoints are in {self.kept_path} (`xrefine-sfm "
            f"restore-keypoints --database {self.database} --from {self.kept_path}` writes them)"
        )

    def commit(self, run: dict) -> None:
        """Record ``run`` in the copy and make it the target (atomically), keeping a backup of an in-place
        original. Refuses (keeping the refined copy) when another process has the database open."""
        if self.scratch or self.work_path is None or self.rows:
            raise RuntimeError("a scratch update cannot be committed")
        finish_copy(self.work_path, run, wal=self._wal)
        for suffix in ("-wal", "-journal"):
            if Path(f"{self.work_path}{suffix}").exists():  # the copy's writer did not close cleanly
                raise RuntimeError(f"{self.work_path}{suffix} is left over; refusing to commit")
        _fsync(self.work_path)
        if self.output is None:
            self._replace_database()
        else:
            _place(self.work_path, self.output, replace=self.overwrite)
        _fsync(self.target.parent)
        self._done = True

    def _replace_database(self) -> None:
        """Replace the user's database with the copy, unless another process has it open or replaced it."""
        target = self.target
        self._check_not_replaced()
        if self._wal:
            self._release()  # lets SQLite fold the WAL back in; a WAL left behind is another process's
            busy = _has_side_files(self.database)
        else:
            busy = not self._lock_exclusively()  # a rollback-journal reader holds a shared lock
        if busy:
            self._keep(_BUSY)
        self._check_not_replaced()  # (again: in WAL mode our lock is gone now)
        if self.backup:
            self.backup_path = _backup(target)
        shutil.copymode(target, self.work_path)
        os.replace(self.work_path, target)
        self._release()

    def _check_not_replaced(self) -> None:
        """Under our lock nobody changes the file, but another run finishing can rename a new one onto it."""
        if _identity(self.database) != self._identity:
            self._keep(_REPLACED)

    def _lock_exclusively(self) -> bool:
        """Trade the write lock for an exclusive one (no reader either); False when a reader holds the file."""
        if lock_exclusively(self._lock):
            return True
        self._release()
        return False

    def _keep(self, why: str) -> None:
        """Stop the commit, keeping the refined copy under a visible name (stale copies are deleted)."""
        self._release()
        self.kept_path = _place(self.work_path, Path(f"{self.target}.refined"), replace=False, number=True)
        self._done = True
        raise XRefineError(f"{self.database}: {why}; the refined database is at {self.kept_path}")

    def __exit__(self, *exc) -> None:
        self._release()
        if not self._done:
            self._remove_copy()

    def _remove_copy(self) -> None:
        if not self.rows:  # (with rows, work_path is the database)
            _remove_copy(self.work_path)

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.rollback()
            self._lock.close()
            self._lock = None


_BUSY = "another process has the database open, so it is not replaced"
_BUSY_ROWS = "another process has the database open, so it is not changed"
_REPLACED = (
    "was replaced by another process during this run (another refinement?), so it is not replaced again"
)


def _writes_rows(database: Path, write: str, in_place: bool) -> bool:
    """Whether a run in place (or a dry run) of ``database`` changes its rows instead of copying it."""
    if write != "auto":
        return write == "rows"
    return (
        database.is_file()
        and database.stat().st_size > COPY_LIMIT_BYTES
        and (in_place or _can_write(database))
    )


def _can_write(database: Path) -> bool:
    """Whether this process can take the database's write lock (file and folder writable)."""
    real = Path(os.path.realpath(database))
    return os.access(real, os.W_OK) and os.access(real.parent, os.W_OK | os.X_OK)


def _replace_in_copy(path: Path, image_ids: Iterable[int], change: KeypointsChange) -> None:
    """The rows of a private copy replaced in one transaction (``commit`` then makes it the database)."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("BEGIN IMMEDIATE")
        replace_rows(conn, image_ids, change, None)
        conn.execute("COMMIT")
    finally:
        conn.close()


def replace_in_transaction(
    conn: sqlite3.Connection,
    target: Path,
    image_ids: Iterable[int],
    change: KeypointsChange,
    run: dict,
    backup: bool,
) -> Path | None:
    """Inside ``conn``'s exclusive transaction on ``target``: replace the rows, record ``run`` and commit,
    the rows replaced first flushed to a new ``NAME.keypoints.bak`` (returned; none without ``backup``)."""
    staging = _new_work_path(target.parent, f"{target.name}{ROWS_BACKUP_SUFFIX}") if backup else None
    kept = KeypointsFile.create(staging, BACKUP, target) if backup else None
    placed = None
    try:
        count = replace_rows(conn, image_ids, change, kept)
        run_id, created = record_run(conn, run)
        if kept is not None:
            kept.set(run_id=run_id, runs_table_created=created, images=count)
            kept.close()
            kept = None
            placed = _place(staging, Path(f"{target}{ROWS_BACKUP_SUFFIX}"), replace=False, number=True)
            _fsync(target.parent)
        conn.execute("COMMIT")  # the one moment the database changes
    except BaseException:
        if kept is not None:
            kept.conn.close()
        conn.rollback()
        for path in (staging, placed):
            if path is not None:
                path.unlink(missing_ok=True)
        raise
    return placed


def restore_keypoints(database: Path, source: Path, backup: bool = True) -> tuple[str, int, Path | None]:
    """Write the rows of a keypoints file into ``database`` in one transaction, under the checks of a run in
    place: a backup (``NAME.keypoints.bak``) gives back the keypoints before its run and removes the run's
    record; refined rows (``NAME.refined-keypoints``) are written as their run would have, with a backup.
    Returns the file's kind, its number of images and the new backup (refined rows only)."""
    database, source = Path(database), Path(source)
    meta, rows = read_keypoints_file(source)
    try:
        check_in_place(database)
        conn = open_locked(database)
        try:
            check_same_images(rows, conn, source, database)
            if meta.get("kind") == BACKUP:
                count = restore_backup(conn, rows, meta, source, database)
                conn.execute("COMMIT")
                return BACKUP, count, None
            if meta.get("kind") != REFINED:
                raise XRefineError(f"{source}: unknown kind of keypoints file {meta.get('kind')!r}")
            image_ids, change = stored_change(rows)
            target = Path(os.path.realpath(database))
            kept = replace_in_transaction(conn, target, image_ids, change, refined_run(meta), backup)
            return REFINED, len(image_ids), kept
        finally:
            conn.close()
    finally:
        rows.close()


def _remove_copy(path: Path | None) -> None:
    """Delete a private copy and SQLite's files beside it."""
    if path is None:
        return
    for suffix in ("", *SIDE_SUFFIXES):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def check_output(output: Path, database: Path, overwrite: bool) -> None:
    """Refuse an ``--output`` that would lose data or that SQLite would delete, before any work."""
    if output.name.endswith(SIDE_SUFFIXES):
        raise XRefineError(
            f"{output}: SQLite treats names ending in {', '.join(SIDE_SUFFIXES)} as a database's "
            "side file (and deletes or replays it); choose another name for the output"
        )
    if output.is_dir():
        raise XRefineError(
            f"{output}: is a folder; --output names the refined database file (e.g. {output / database.name})"
        )
    check_outputs([("--output", output)], [("--database", database)], overwrite=overwrite, error=XRefineError)


def check_in_place(database: Path) -> None:
    """Refuse to refine a database in place that cannot be replaced: a read-only file or folder."""
    real = Path(os.path.realpath(database))
    if not os.access(real, os.W_OK):
        raise XRefineError(
            f"{database}: the database file is read-only; pass --output to write a refined copy "
            "elsewhere (or make it writable)"
        )
    _check_writable_folder(real.parent, database)


def _check_writable_folder(folder: Path, label: Path) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise XRefineError(
            f"{label}: cannot write in the folder {folder} (no permission); pass --output to write elsewhere"
        )


def remove_stale_copies(target: Path) -> None:
    """Delete the working copies of ``target`` that processes which have ended left behind (a killed run);
    those of a running process stay, and so do those of older versions (no process id in the name)."""
    prefix = f".{target.name}"
    for path in sorted(target.parent.glob(f"{glob.escape(prefix)}.*{TMP_SUFFIX}*")):
        match = _WORK_NAME.search(path.name, len(prefix))
        if match is None:
            logger.warning(
                "%s: a working copy left by an older version; delete it unless a refinement of %s is running",
                path,
                target,
            )
        elif not _process_alive(int(match.group(1))):
            path.unlink(missing_ok=True)
            logger.warning("removed %s, left by a run that ended (process %s)", path, match.group(1))


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _identity(path: Path) -> tuple[int, int] | None:
    """Which file ``path`` is now (following symlinks): a replaced file has another identity."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        return None
    return info.st_dev, info.st_ino


def _new_work_path(folder: Path | None, name: str) -> Path:
    """An empty new ``.NAME.PID.XXXX.xrefine-tmp`` (the process id tells a stale copy from a live one)."""
    try:
        fd, path = tempfile.mkstemp(prefix=f".{name}.{os.getpid()}.", suffix=TMP_SUFFIX, dir=folder)
    except OSError as err:
        raise XRefineError(
            f"{folder / name if folder else name}: cannot create a working copy in "
            f"{folder or 'the temp folder'} ({err.strerror})"
        ) from None
    os.close(fd)
    return Path(path)


def set_new_file_mode(path: Path) -> None:
    """The permissions of a new file (mkstemp makes 0600); in place, ``commit`` copies the original's."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def _backup(source: Path) -> Path:
    """A new hard link (or, without hard links, a copy) of ``source`` at ``NAME.bak`` or the first free
    ``NAME.bak.N``: a backup made by an earlier run, maybe of the only unrefined original, is never replaced."""
    try:
        return _place(source, Path(f"{source}{BACKUP_SUFFIX}"), replace=False, number=True, keep_source=True)
    except OSError:  # file systems without hard links
        staging = _new_work_path(source.parent, f"{source.name}{BACKUP_SUFFIX}")
        shutil.copy2(source, staging)
        _fsync(staging)
        return _place(staging, Path(f"{source}{BACKUP_SUFFIX}"), replace=False, number=True)


def _place(
    source: Path, destination: Path, replace: bool, number: bool = False, keep_source: bool = False
) -> Path:
    """Give ``source`` the name ``destination`` atomically; without ``replace`` never over an existing file
    (``number``: then the first free ``destination.1``, ``.2``...). ``keep_source``: add the name (a hard link)."""
    if replace:
        os.replace(source, destination)
        return destination
    for n in itertools.count():
        candidate = Path(f"{destination}.{n}") if n else destination
        if _claim(source, candidate, keep_source):
            return candidate
        if not number:
            raise XRefineError(f"{candidate}: appeared during this run; pass --overwrite to replace it")
    raise AssertionError("unreachable")


def _claim(source: Path, name: Path, keep_source: bool) -> bool:
    """Give ``source`` the new name ``name``; False when the name is taken (even by another process just now)."""
    try:
        os.link(source, name)
    except FileExistsError:
        return False
    except OSError:  # no hard links here
        if keep_source:
            raise
        if name.exists() or name.is_symlink():
            return False
        os.replace(source, name)  # (a small race that only file systems without hard links have)
        return True
    if not keep_source:
        source.unlink()
    return True


def _has_side_files(path: Path) -> bool:
    """Once our last connection is closed, SQLite removes the WAL; if one is left (or a rollback journal),
    another process has the file open, and its WAL would later be applied to the file that replaced it."""
    return any(Path(f"{path}{suffix}").exists() for suffix in ("-wal", "-journal"))


def _fsync(path: Path) -> None:
    """Flush a file's data, or a folder's entries, to disk (SQLite in COLMAP's settings never does)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
