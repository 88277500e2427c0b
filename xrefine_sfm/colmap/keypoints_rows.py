"""Changing a database's keypoints rows in place, in one SQLite transaction, their old rows kept in a small file.

The whole-file copy of ``atomic.DatabaseUpdate`` costs the database's size in disk and time, and descriptors
dominate that size (10^5 images x 8k SIFT keypoints: about 100 GB of descriptors for 19 GB of keypoints). A
refinement changes only the x, y of keypoints, so here:
- ``replace_rows`` replaces each refined image's keypoints row inside the caller's exclusive transaction,
  copying the row it replaces into a *keypoints file* first. SQLite's journal (the database's own mode, rollback
  or WAL, ``synchronous=FULL``) makes a crash at any moment leave the old rows or all the new ones;
- a keypoints file is a SQLite file that holds COLMAP's ``keypoints`` table for some images, their names, and
  what it is (``KEYPOINTS_FILE_TABLE``): the *backup* of the rows a run replaced (``NAME.keypoints.bak``: of
  a row whose other columns stay, only its x, y and the blob's SHA-256), or the refined rows of a run that
  found the database busy (``NAME.refined-keypoints``);
- ``others_have_open`` sees another process's connection through the locks SQLite holds on the file;
- ``restore_keypoints`` writes a keypoints file's rows back in one transaction (``xrefine-sfm
  restore-keypoints``): a backup restores the keypoints before its run, byte for byte, and removes the run's
  record; refined rows are written as their run would have, with a backup.
Extra disk: the backup (x, y: a third of 6-column keypoints) plus the journal (the pages changed): about
1.4x the keypoints table, whatever the descriptors.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import XRefineError
from .database import RUNS_SCHEMA, RUNS_TABLE, check_integrity, open_checked

KEYPOINTS_FILE_TABLE = "xrefine_keypoints_file"  # key -> value: what a keypoints file holds
BACKUP = "backup"  # a keypoints file's kinds
REFINED = "refined"
# SQLite's unix locks on a database file (os_unix.c): a reader holds a read lock on SHARED_SIZE bytes from
# SHARED_FIRST, a writer a write lock there; in WAL mode every open connection holds its read lock.
_PENDING_BYTE = 0x40000000
_SHARED_FIRST = _PENDING_BYTE + 2
_SHARED_SIZE = 510


def others_have_open(path: Path) -> bool:
    """Whether another process has ``path`` open through SQLite: in WAL mode any connection (it holds a read
    lock as long as it is open), in rollback-journal mode one inside a transaction (an idle connection holds
    no lock, and rereads the file at its next transaction). Read from the kernel's table of locks
    (``/proc/locks``), not by opening the file: closing any descriptor of a file drops every POSIX lock this
    process holds on it, our own connection's included."""
    try:
        table = Path("/proc/locks").read_text().splitlines()
    except OSError:  # not Linux: SQLite's side files are all there is to see
        return any(Path(f"{path}{suffix}").exists() for suffix in ("-wal", "-journal"))
    info = os.stat(path)
    file_id = f"{os.major(info.st_dev):02x}:{os.minor(info.st_dev):02x}:{info.st_ino}"
    for line in table:
        fields = [f for f in line.split() if f != "->"]  # "->": a request waiting for the lock above it
        if len(fields) < 8 or fields[5] != file_id or fields[4] == str(os.getpid()):
            continue
        start, end = int(fields[6]), fields[7]
        if start < _SHARED_FIRST + _SHARED_SIZE and (end == "EOF" or int(end) >= _PENDING_BYTE):
            return True
    return False


def lock_exclusively(conn: sqlite3.Connection) -> bool:
    """Trade ``conn``'s write transaction for an exclusive one (in rollback-journal mode no reader either),
    at ``synchronous=FULL`` (its commit is on disk when it returns, whatever COLMAP set); False, with no
    transaction left, when a reader holds the file or another process committed meanwhile."""
    version = conn.execute("PRAGMA data_version").fetchone()[0]
    conn.rollback()
    conn.execute("PRAGMA synchronous=FULL")  # (only outside a transaction)
    try:
        conn.execute("BEGIN EXCLUSIVE")
    except sqlite3.OperationalError:
        return False
    if conn.execute("PRAGMA data_version").fetchone()[0] != version:
        conn.rollback()
        return False
    return True


@dataclass
class KeypointsFile:
    """A keypoints file being written under a private name; ``close`` flushes it to disk."""

    path: Path
    conn: sqlite3.Connection

    @classmethod
    def create(cls, path: Path, kind: str, database: Path) -> KeypointsFile:
        conn = sqlite3.connect(path, isolation_level=None)
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("BEGIN")
        conn.execute(
            "CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, "
            "cols INTEGER NOT NULL, data BLOB, xy BLOB, sha256 TEXT)"
        )
        conn.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY NOT NULL, name TEXT NOT NULL)")
        conn.execute(f"CREATE TABLE {KEYPOINTS_FILE_TABLE} (key TEXT PRIMARY KEY NOT NULL, value TEXT)")
        keypoints_file = cls(Path(path), conn)
        keypoints_file.set(kind=kind, database=str(database))
        return keypoints_file

    def add(self, image_id: int, name: str, rows: int, cols: int, data: bytes | None) -> None:
        """A whole row, as COLMAP stores it."""
        self.conn.execute(
            "INSERT INTO keypoints VALUES (?, ?, ?, ?, NULL, NULL)", (image_id, rows, cols, data)
        )
        self.conn.execute("INSERT INTO images VALUES (?, ?)", (image_id, name))

    def add_replaced(self, image_id: int, name: str, old: tuple, new: np.ndarray) -> None:
        """The row ``old`` (rows, cols, data) that ``new`` replaces: where only x, y change (a refinement),
        only its x, y and the SHA-256 of its blob (a third of a 6-column row: the restore rebuilds the
        blob from the row then in the database and checks it against the digest); else the whole row."""
        rows, cols, data = old
        stored = np.frombuffer(data or b"", np.float32).reshape(rows, cols)
        if new.shape != stored.shape or cols < 2 or new[:, 2:].tobytes() != stored[:, 2:].tobytes():
            self.add(image_id, name, rows, cols, data)
            return
        self.conn.execute(
            "INSERT INTO keypoints VALUES (?, ?, ?, NULL, ?, ?)",
            (image_id, rows, cols, stored[:, :2].tobytes(), hashlib.sha256(data or b"").hexdigest()),
        )
        self.conn.execute("INSERT INTO images VALUES (?, ?)", (image_id, name))

    def set(self, **values) -> None:
        self.conn.executemany(
            f"INSERT OR REPLACE INTO {KEYPOINTS_FILE_TABLE} VALUES (?, ?)",
            [(key, None if value is None else str(value)) for key, value in values.items()],
        )

    def close(self) -> None:
        """Commit (SQLite syncs the file at ``synchronous=FULL``) and close."""
        try:
            self.conn.execute("COMMIT")
        finally:
            self.conn.close()


# (image id, its stored keypoints [N, C] float32, read-only) -> its new keypoints
KeypointsChange = Callable[[int, np.ndarray], np.ndarray]


def changed_rows(
    conn: sqlite3.Connection, image_ids: Iterable[int], change: KeypointsChange
) -> Iterator[tuple[int, tuple, np.ndarray]]:
    """``(image id, its stored row (rows, cols, data), its new keypoints)``, one image at a time, read through
    ``conn`` (inside its write transaction another connection could not read the pages it changed)."""
    for image_id in image_ids:
        old = conn.execute(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (int(image_id),)
        ).fetchone()
        if old is None:
            raise RuntimeError(f"image {image_id} has no keypoints row to update")
        stored = np.frombuffer(old[2] or b"", np.float32).reshape(old[0], old[1])
        yield int(image_id), old, np.ascontiguousarray(change(int(image_id), stored), np.float32)


def replace_rows(
    conn: sqlite3.Connection, image_ids: Iterable[int], change: KeypointsChange, backup: KeypointsFile | None
) -> int:
    """Inside ``conn``'s open write transaction, replace the keypoints row of each image by ``change`` of
    it (float32, COLMAP's layout), copying the row replaced into ``backup`` first. Returns the number of
    images."""
    names = dict(conn.execute("SELECT image_id, name FROM images")) if backup is not None else {}
    count = 0
    for image_id, old, kps in changed_rows(conn, image_ids, change):
        if backup is not None:
            backup.add_replaced(image_id, names[image_id], old, kps)
        conn.execute(
            "UPDATE keypoints SET rows = ?, cols = ?, data = ? WHERE image_id = ?",
            (kps.shape[0], kps.shape[1], kps.tobytes(), image_id),
        )
        count += 1
    return count


def record_run(conn: sqlite3.Connection, run: dict) -> tuple[int, bool]:
    """Insert ``run`` into the runs table inside ``conn``'s transaction: its run id, and whether the table
    was created for it (a restore then drops it again)."""
    created = (
        conn.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (RUNS_TABLE,)
        ).fetchone()
        is None
    )
    conn.execute(f"CREATE TABLE IF NOT EXISTS {RUNS_TABLE} ({RUNS_SCHEMA})")
    cursor = conn.execute(
        f"INSERT INTO {RUNS_TABLE} ({', '.join(run)}) VALUES ({', '.join('?' * len(run))})",
        tuple(run.values()),
    )
    return int(cursor.lastrowid), created


def read_keypoints_file(path: Path) -> tuple[dict[str, str], sqlite3.Connection]:
    """What a keypoints file is (``KEYPOINTS_FILE_TABLE``) and a read-only connection to its rows."""
    path = Path(path)
    if not path.is_file():
        raise XRefineError(f"{path}: keypoints file not found")
    conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        meta = dict(conn.execute(f"SELECT key, value FROM {KEYPOINTS_FILE_TABLE}"))
    except sqlite3.DatabaseError:
        conn.close()
        raise XRefineError(
            f"{path}: not a keypoints file written by xrefine-sfm refine (NAME.keypoints.bak or "
            "NAME.refined-keypoints)"
        ) from None
    return meta, conn


def check_same_images(
    source: sqlite3.Connection, target: sqlite3.Connection, path: Path, database: Path
) -> None:
    """A keypoints file's images must be the database's: same ids, same names, as many keypoints each."""
    names = dict(target.execute("SELECT image_id, name FROM images"))
    shapes = {
        image_id: (rows, cols)
        for image_id, rows, cols in target.execute("SELECT image_id, rows, cols FROM keypoints")
    }
    for image_id, name, rows, cols in source.execute(
        "SELECT i.image_id, i.name, k.rows, k.cols FROM images i JOIN keypoints k USING (image_id)"
    ):
        if names.get(image_id) != name:
            found = f"names {names[image_id]!r}" if image_id in names else "lacks"
            raise XRefineError(
                f"{path}: holds the keypoints of image {image_id} {name!r}, which {database} {found}: "
                "not a keypoints file of this database"
            )
        if shapes.get(image_id) != (rows, cols):
            found = " x ".join(map(str, shapes.get(image_id, ("none",))))
            raise XRefineError(
                f"{path}: holds {rows} x {cols} keypoints of image {name!r}, {database} {found}: not a "
                "keypoints file of this database as it is now"
            )


def open_locked(database: Path) -> sqlite3.Connection:
    """The database checked (``quick_check``) under an exclusive transaction that nobody else shares."""
    conn = open_checked(database, writable=True)
    try:
        check_integrity(conn, database)
        if others_have_open(database) or not lock_exclusively(conn):
            raise XRefineError(f"{database}: another process has the database open; close it and retry")
    except BaseException:
        conn.close()
        raise
    return conn


def stored_change(source: sqlite3.Connection) -> tuple[list[int], KeypointsChange]:
    """The images of a keypoints file and the change that gives each its stored keypoints."""
    image_ids = [row[0] for row in source.execute("SELECT image_id FROM keypoints ORDER BY image_id")]

    def change(image_id: int, _: np.ndarray) -> np.ndarray:
        rows, cols, data = source.execute(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)
        ).fetchone()
        return np.frombuffer(data or b"", np.float32).reshape(rows, cols)

    return image_ids, change


def restore_backup(
    conn: sqlite3.Connection, source: sqlite3.Connection, meta: dict[str, str], path: Path, database: Path
) -> int:
    """Inside ``conn``'s transaction: the backup's rows as they were (blobs byte for byte, checked against
    their digests where only x, y were kept) and its run's record removed (the runs table too when that
    run created it); returns the number of images."""
    count = 0
    backed_up = source.execute(
        "SELECT k.image_id, i.name, rows, cols, data, xy, sha256 FROM keypoints k "
        "JOIN images i USING (image_id)"
    )
    for image_id, name, rows, cols, data, xy, digest in backed_up:
        if data is None and rows:
            now = conn.execute("SELECT data FROM keypoints WHERE image_id = ?", (image_id,)).fetchone()[0]
            kps = np.frombuffer(now, np.float32).reshape(rows, cols).copy()
            kps[:, :2] = np.frombuffer(xy, np.float32).reshape(rows, 2)
            data = kps.tobytes()
            if hashlib.sha256(data).hexdigest() != digest:
                raise XRefineError(
                    f"{path}: the keypoints of image {name!r} in {database} changed since that run beyond their "
                    "x, y: the backup cannot give back their old blob; nothing restored"
                )
        conn.execute(
            "UPDATE keypoints SET rows = ?, cols = ?, data = ? WHERE image_id = ?",
            (rows, cols, data, image_id),
        )
        count += 1
    has_runs = conn.execute("SELECT 1 FROM sqlite_master WHERE name = ?", (RUNS_TABLE,)).fetchone()
    if meta.get("run_id") and has_runs:
        conn.execute(f"DELETE FROM {RUNS_TABLE} WHERE run_id = ?", (int(meta["run_id"]),))
        empty = conn.execute(f"SELECT count(*) FROM {RUNS_TABLE}").fetchone()[0] == 0
        if meta.get("runs_table_created") == "True" and empty:
            conn.execute(f"DROP TABLE {RUNS_TABLE}")
    return count


def refined_run(meta: dict[str, str]) -> dict:
    """The run record a refined keypoints file carries (written with its rows)."""
    return json.loads(meta["run"])
