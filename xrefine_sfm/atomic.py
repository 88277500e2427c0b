"""Changing a database file so that a process killed at any moment leaves the old file or the complete new one.

All work happens on a private copy in the target's folder (same filesystem, so ``os.replace`` is atomic):
1. check the user's database and lock it: in place, the SQLite write lock (no other process can commit a
   change that the replacement would lose); with ``--output``, only a read-only snapshot;
2. copy it with SQLite's backup API into ``.NAME.XXXX.xrefine-tmp`` next to the target;
3. the caller reads and writes that copy (through pycolmap, which modifies whatever it opens);
4. ``commit``: flush the copy to disk, hard-link the original to ``NAME.bak`` (unless no backup is wanted),
   then ``os.replace`` the copy onto the target.
On any error before ``commit`` the copy is deleted and the user's file was never written. A killed process
can leave a stale ``.xrefine-tmp`` file behind; it is never read again and may be deleted.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from . import XRefineError, logger
from .database import open_checked, snapshot

TMP_SUFFIX = ".xrefine-tmp"
BACKUP_SUFFIX = ".bak"


class DatabaseUpdate:
    """``with DatabaseUpdate(db, output) as update:`` work on ``update.work_path``, then ``update.commit()``.

    ``scratch`` (a dry run): the copy goes to the system's temporary folder and cannot be committed.
    """

    def __init__(self, database: Path, output: Path | None = None, backup: bool = True, scratch: bool = False):
        self.database = Path(database)
        self.output = Path(output) if output is not None else None
        self.target = self.output or self.database
        self.backup = backup and self.output is None
        self.scratch = scratch
        self.work_path: Path | None = None
        self.backup_path: Path | None = None
        self._lock = None
        self._done = False

    def __enter__(self) -> "DatabaseUpdate":
        if self.output is not None:
            if self.output.exists() and self.database.exists() and os.path.samefile(self.output, self.database):
                raise XRefineError(f"{self.output}: --output is the input database; leave --output out to refine "
                                   "it in place (a backup is kept)")
            if not self.output.parent.is_dir():
                raise XRefineError(f"{self.output}: the output folder {self.output.parent} does not exist")
        in_place = self.output is None and not self.scratch
        connection = open_checked(self.database, writable=in_place)
        try:
            folder = None if self.scratch else self.target.parent
            try:
                fd, name = tempfile.mkstemp(prefix=f".{self.target.name}.", suffix=TMP_SUFFIX, dir=folder)
            except OSError as err:
                raise XRefineError(f"{self.target}: cannot create a working copy in {folder or 'the temp folder'} "
                                   f"({err.strerror}); pass --output to write elsewhere") from None
            os.close(fd)
            self.work_path = Path(name)
            _set_mode(self.work_path, self.database if in_place else None)
            if in_place:
                # Keep the write lock; copy through a second (reading) connection of the same library:
                # SQLite's backup cannot read from a connection that holds a write transaction.
                self._lock = connection
                reader = open_checked(self.database, writable=False)
                try:
                    snapshot(reader, self.work_path)
                finally:
                    reader.close()
            else:
                snapshot(connection, self.work_path)
                connection.close()
        except BaseException:
            connection.close()
            self._lock = None
            self._remove_work()
            raise
        return self

    def commit(self) -> None:
        """Make the refined copy the target (atomically), keeping ``NAME.bak`` of an in-place original."""
        if self.scratch or self.work_path is None:
            raise RuntimeError("a scratch update cannot be committed")
        for suffix in ("-wal", "-journal"):
            if Path(f"{self.work_path}{suffix}").exists():  # the copy's writer did not close cleanly
                raise RuntimeError(f"{self.work_path}{suffix} is left over; refusing to commit")
        _fsync(self.work_path)
        if self.output is None:
            self._release()  # lets SQLite fold any WAL of the original back in before we replace it
            if _in_use(self.database):
                self._done = True  # keep the copy: the user's work is not lost
                raise XRefineError(f"{self.database}: another process has the database open, so it is not "
                                   f"replaced; the refined database is at {self.work_path}")
            if self.backup:
                self.backup_path = Path(f"{self.database}{BACKUP_SUFFIX}")
                if self.backup_path.exists():
                    logger.info("replacing the older backup %s", self.backup_path)
                _link_or_copy(self.database, self.backup_path)
        os.replace(self.work_path, self.target)
        _fsync(self.target.parent)
        self._done = True

    def __exit__(self, *exc) -> None:
        self._release()
        if not self._done:
            self._remove_work()

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.rollback()
            self._lock.close()
            self._lock = None

    def _remove_work(self) -> None:
        if self.work_path is None:
            return
        for suffix in ("", "-wal", "-shm", "-journal"):
            Path(f"{self.work_path}{suffix}").unlink(missing_ok=True)


def _in_use(path: Path) -> bool:
    """Once our last connection is closed, SQLite removes the WAL; if one is left (or a rollback journal),
    another process has the file open, and its WAL would later be applied to the file that replaced it."""
    return any(Path(f"{path}{suffix}").exists() for suffix in ("-wal", "-journal"))


def _set_mode(path: Path, like: Path | None) -> None:
    """The permissions of ``like`` (the database being replaced), or of a new file (mkstemp makes 0600)."""
    if like is not None:
        shutil.copymode(like, path)
    else:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(path, 0o666 & ~umask)


def _link_or_copy(source: Path, destination: Path) -> None:
    """``destination`` becomes the current ``source`` (a hard link when possible: instant, no extra space),
    swapped in atomically so a crash never leaves a half-written backup."""
    staging = destination.with_name(f".{destination.name}.{os.getpid()}{TMP_SUFFIX}")
    staging.unlink(missing_ok=True)
    try:
        os.link(source, staging)
    except OSError:  # file systems without hard links
        shutil.copy2(source, staging)
        _fsync(staging)
    os.replace(staging, destination)


def _fsync(path: Path) -> None:
    """Flush a file's data, or a folder's entries, to disk (SQLite in COLMAP's settings never does)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
