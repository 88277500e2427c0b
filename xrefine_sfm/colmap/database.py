"""Reading and writing a COLMAP database: cameras, images, keypoints, matches.

Two layers, because ``pycolmap.Database.open`` writes to every file it opens (it bumps the SQLite header and
creates COLMAP's tables in any SQLite file, and switches it to WAL mode):
- ``open_checked`` looks at the user's file with Python's ``sqlite3`` only (read-only unless we are going to
  replace it): is it a COLMAP database, is another process writing to it, which runs refined it
  (``read_runs``). ``snapshot`` copies it with SQLite's backup API (consistent even with a WAL file next to it).
- ``read_database`` uses pycolmap on a private copy, never on the user's file; ``write_keypoints`` writes
  with ``sqlite3`` only, so that the copy which replaces the user's file keeps the input's schema (pycolmap
  brings an older COLMAP's database, 3.8, to COLMAP 4's when it opens it);
  ``finish_copy`` then records the run in it (the ``xrefine_runs`` table) and restores its journal mode.
  ``database_stream`` reads the copy with ``sqlite3`` a piece at a time instead (what ``refine`` uses).
  ``open_database`` is the package's one pycolmap handle: the other steps (triangulation, hloc import, the
  benchmark) open the databases they build or privately copied through it.

Never open the same file through ``sqlite3`` and pycolmap in one process at the same time: they link
different SQLite libraries whose POSIX locks do not see each other.
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from .. import XRefineError, logger

REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")
MATCH_SOURCES = {
    "verified": "inlier matches of the two-view geometries (what COLMAP triangulates)",
    "raw": "the raw matches table (before geometric verification)",
}
LOCK_TIMEOUT_S = 2.0  # how long to wait for another process's lock before reporting it
# Each refinement that wrote a database, recorded in it: a refined database is recognised (see refinement/engine.py).
RUNS_TABLE = "xrefine_runs"
RUNS_SCHEMA = (
    "run_id INTEGER PRIMARY KEY, time TEXT NOT NULL, version TEXT NOT NULL, options TEXT NOT NULL, "
    "weights TEXT, weights_sha256 TEXT, images INTEGER, tracks INTEGER, keypoints_total INTEGER, "
    "keypoints_refined INTEGER NOT NULL"
)
# The table whose blobs each match source reads (rows x 2 uint32; keypoints are rows x cols float32).
MATCH_TABLES = {"verified": "two_view_geometries", "raw": "matches"}
# Keypoints farther outside their image than this fraction of its long edge mean a wrong camera size or
# coordinate convention; nearer ones are detector rounding (hloc's SIFT: up to 0.5 px past the border once
# imported), which refinement leaves unrefined (see refine._outside_keypoints).
FAR_OUTSIDE = 0.02


@dataclass
class ImageInfo:
    image_id: int
    name: str
    camera_id: int
    width: int  # of its camera
    height: int


@dataclass
class DatabaseContents:
    """What refinement needs from a database; keypoints keep all their columns (2, 4 or 6), as float32."""

    images: list[ImageInfo]
    keypoints: Mapping[int, np.ndarray]  # image id -> [N, 2|4|6] float32 (in memory, or database_stream's)
    # (image i < j, matches [M, 2]); empty where the matches are streamed (database_stream.StreamedDatabase)
    pairs: list[tuple[int, int, np.ndarray]] = field(default_factory=list)


def open_checked(path: Path, writable: bool) -> sqlite3.Connection:
    """A ``sqlite3`` connection to a verified COLMAP database, holding a lock for as long as it is open.

    ``writable``: take the write lock (``BEGIN IMMEDIATE``), so no other process can commit until we have
    replaced the file; otherwise open read-only and start a read transaction (a consistent snapshot).
    """
    path = Path(path)
    if not path.exists():
        raise XRefineError(f"{path}: database not found")
    if not path.is_file():
        raise XRefineError(f"{path}: not a file (expected a COLMAP database)")
    wal = Path(f"{path}-wal")
    unused_wal = is_wal(path) and (not wal.exists() or wal.stat().st_size == 0)  # nobody's pending changes
    try:
        # To read a WAL database nobody has open, a read-write connection (that writes nothing): the last
        # one to close removes the -wal and -shm files that SQLite creates; a read-only one leaves them.
        conn = _connect(path, "rw" if writable or (unused_wal and not wal.exists()) else "ro", lock=writable)
    except sqlite3.OperationalError as err:
        if writable or not unused_wal:
            if not writable and is_wal(path) and not os.access(path.parent, os.W_OK | os.X_OK):
                raise XRefineError(
                    f"{path}: cannot read it in the read-only folder {path.parent}: its {wal.name} file "
                    "holds changes that SQLite reads only with a -shm file it cannot create there; copy "
                    f"the database with its {wal.name} to a folder you can write"
                ) from None
            raise _open_error(path, err) from None
        # A WAL database in a folder we cannot write: SQLite cannot create its -shm file to read it. With no
        # changes pending in a -wal file, the database file is complete: it can be read as an immutable file.
        try:
            conn = _connect(path, "ro&immutable=1", lock=False)
        except sqlite3.Error as again:
            raise _open_error(path, again) from None
    except sqlite3.Error as err:
        raise _open_error(path, err) from None
    tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    missing = [t for t in REQUIRED_TABLES if t not in tables]
    if missing:
        conn.close()
        raise XRefineError(
            f"{path}: not a COLMAP database (no table{'s' if len(missing) > 1 else ''} {', '.join(missing)})"
        )
    return conn


def check_integrity(conn: sqlite3.Connection, path: Path) -> None:
    """SQLite's ``quick_check`` on the database behind ``conn``: a damaged file is refused before it is
    refined (in place it would stay damaged). It reads every page once and checks the b-trees, not whether
    the indexes agree with their tables (``integrity_check``, several times slower on large files)."""
    try:
        problems = [row[0] for row in conn.execute("PRAGMA quick_check(1)")]
    except sqlite3.DatabaseError as err:
        problems = [str(err)]
    if problems != ["ok"]:
        first = " ".join(problems[0].replace("*** in database main ***", "").split())
        raise XRefineError(
            f"{path}: the database is damaged (SQLite: {first[:160]}); restore it from a backup "
            "(NAME.bak) or try `sqlite3 DB .recover`"
        )


def _connect(path: Path, mode: str, lock: bool) -> sqlite3.Connection:
    """A connection to ``path`` inside a started transaction (with ``lock``, the write lock)."""
    conn = sqlite3.connect(
        f"{path.resolve().as_uri()}?mode={mode}", uri=True, timeout=LOCK_TIMEOUT_S, isolation_level=None
    )
    try:
        conn.execute("BEGIN IMMEDIATE" if lock else "BEGIN")
        conn.execute("SELECT count(*) FROM sqlite_master").fetchone()  # takes the read lock now
    except sqlite3.Error:
        conn.close()
        raise
    return conn


def _open_error(path: Path, err: sqlite3.Error) -> XRefineError:
    if isinstance(err, sqlite3.OperationalError):
        if "locked" in str(err) or "busy" in str(err):
            return XRefineError(
                f"{path}: the database is locked by another process that is writing to it; "
                "wait for it to finish (or close COLMAP) and retry"
            )
        if "readonly" in str(err):
            return XRefineError(f"{path}: the database is read-only; pass --output to write a refined copy")
        return XRefineError(f"{path}: cannot read the database: {err}")
    if isinstance(err, sqlite3.DatabaseError):
        return XRefineError(f"{path}: not a COLMAP database (SQLite: {err})")
    return XRefineError(f"{path}: cannot open the database: {err}")


def is_wal(path: Path) -> bool:
    """Whether ``path`` is in WAL mode (the one journal mode stored in the file: header bytes 18-19 are 2)."""
    with open(path, "rb") as f:
        return f.read(20)[18:20] == b"\x02\x02"


def read_runs(conn: sqlite3.Connection) -> list[dict]:
    """The refinements recorded in the database behind ``conn`` (oldest first); none for a fresh database."""
    if (
        conn.execute(
            "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (RUNS_TABLE,)
        ).fetchone()
        is None
    ):
        return []
    cursor = conn.execute(f"SELECT * FROM {RUNS_TABLE} ORDER BY run_id")
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row)) for row in cursor]


def finish_copy(path: Path, run: dict, wal: bool) -> None:
    """Record ``run`` (the columns of ``RUNS_SCHEMA``) in the private copy ``path`` and give it the input's
    journal mode (pycolmap switches every file it opens to WAL). COLMAP ignores tables it does not know."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute(f"CREATE TABLE IF NOT EXISTS {RUNS_TABLE} ({RUNS_SCHEMA})")
        columns = ", ".join(run)
        conn.execute(
            f"INSERT INTO {RUNS_TABLE} ({columns}) VALUES ({', '.join('?' * len(run))})", tuple(run.values())
        )
        conn.execute(f"PRAGMA journal_mode={'WAL' if wal else 'DELETE'}")
    finally:
        conn.close()


def snapshot(conn: sqlite3.Connection, target: Path) -> None:
    """Copy the database behind ``conn`` into ``target`` (a new file) with SQLite's online backup."""
    copy = sqlite3.connect(target)
    try:
        conn.backup(copy)
    finally:
        copy.close()


def read_database(path: Path, label: Path, matches: str = "verified") -> DatabaseContents:
    """Images, keypoints and the chosen matches of a private copy ``path``; errors name ``label``."""
    check_blobs(path, label, match_table(matches))
    try:
        contents = _read(path, label, matches)
    except XRefineError:
        raise
    except RuntimeError as err:  # pycolmap's errors are multi-line C++ messages
        first = next((line for line in str(err).splitlines() if line.strip()), type(err).__name__)
        raise XRefineError(f"{label}: cannot read the database: {first[:200]}") from None
    validate(contents, label)
    return contents


def match_table(matches: str) -> str:
    """The table that holds ``matches`` (a ``MATCH_SOURCES`` name); one clear error for another name."""
    if matches not in MATCH_SOURCES:
        raise XRefineError(f"unknown match source {matches!r}; choose from {', '.join(MATCH_SOURCES)}")
    return MATCH_TABLES[matches]


def missing_camera(label: Path, name: str, camera_id: int) -> XRefineError:
    return XRefineError(f"{label}: image {name!r} refers to camera {camera_id}, which the database lacks")


def warn_unconfigured(label: Path, count: int) -> None:
    """Two-view geometries without a configuration are refined, but COLMAP 4.2 will not triangulate them."""
    if count:
        logger.warning(
            "%s: %d two-view geometries have no configuration (written by an outdated tool); they are "
            "refined, but COLMAP 4.2 skips them when triangulating",
            label,
            count,
        )


def check_not_empty(label: Path, num_images: int, keypoint_counts: Iterable[int]) -> None:
    """One clear error for a database with nothing to refine."""
    if not num_images:
        raise XRefineError(f"{label}: no images")
    if not any(keypoint_counts):
        raise XRefineError(f"{label}: no keypoints (run feature extraction first)")


def check_blobs(path: Path, label: Path, table: str) -> None:
    """One clear error for a keypoint or match blob shorter or longer than its rows x cols (pycolmap stops
    with a C++ check on it); read with ``sqlite3`` before pycolmap opens the copy ``path``."""
    conn = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
    try:
        bad = conn.execute(
            "SELECT k.image_id, i.name, k.rows, k.cols, length(k.data) FROM keypoints k "
            "LEFT JOIN images i ON i.image_id = k.image_id WHERE k.rows > 0 AND "
            "(k.data IS NULL OR length(k.data) != k.rows * k.cols * 4) LIMIT 1"
        ).fetchone()
        if bad is not None:
            image_id, name, rows, cols, size = bad
            raise XRefineError(
                f"{label}: the keypoints of image {name or image_id!r} are damaged: {rows} x {cols} "
                f"floats need {rows * cols * 4} bytes, the stored blob has {size or 0}"
            )
        bad = conn.execute(
            f"SELECT pair_id, rows, cols, length(data) FROM {table} WHERE rows > 0 AND "
            "(data IS NULL OR length(data) != rows * cols * 4) LIMIT 1"
        ).fetchone()
    finally:
        conn.close()
    if bad is not None:
        pair_id, rows, cols, size = bad
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        raise XRefineError(
            f"{label}: the {table} of images {i} and {j} are damaged: {rows} x {cols} "
            f"indices need {rows * cols * 4} bytes, the stored blob has {size or 0}"
        )


def open_database(path: Path) -> pycolmap.Database:
    """pycolmap's handle on ``path`` (use it as a context manager). It writes to the file it opens: only for
    a database this package creates or a private copy (``snapshot``), never the user's file."""
    return pycolmap.Database.open(path)


def _read(path: Path, label: Path, matches: str) -> DatabaseContents:
    with open_database(path) as db:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        images = []
        for im in sorted(db.read_all_images(), key=lambda im: im.image_id):
            camera = cameras.get(im.camera_id)
            if camera is None:
                raise missing_camera(label, im.name, im.camera_id)
            images.append(ImageInfo(im.image_id, im.name, im.camera_id, camera.width, camera.height))
        keypoints = {im.image_id: keypoint_array(db.read_keypoints(im.image_id)) for im in images}
        if matches == "verified":
            pair_ids, geometries = db.read_two_view_geometries()
            warn_unconfigured(
                label,
                sum(
                    g.config == pycolmap.TwoViewGeometryConfiguration.UNDEFINED and len(g.inlier_matches) > 0
                    for g in geometries
                ),
            )
            pair_matches = [g.inlier_matches for g in geometries]
        else:
            pair_ids, pair_matches = db.read_all_matches()
    pairs = [
        (*pycolmap.pair_id_to_image_pair(pid), np.asarray(m, np.int64).reshape(-1, 2))
        for pid, m in zip(pair_ids, pair_matches)
        if len(m)
    ]
    return DatabaseContents(images=images, keypoints=keypoints, pairs=pairs)


def keypoint_array(kps: np.ndarray) -> np.ndarray:
    kps = np.asarray(kps, np.float32)
    return kps if kps.ndim == 2 and kps.shape[1] >= 2 else np.zeros((0, 2), np.float32)


def check_finite_keypoints(keypoints: np.ndarray, image: str, label: Path | str) -> None:
    """One clear error for a NaN or infinite keypoint, which COLMAP would put into a model unnoticed."""
    bad = ~np.isfinite(keypoints[:, :2]).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise XRefineError(
            f"{label}: keypoint {k} of image {image!r} is not a finite number "
            f"({keypoints[k, 0]}, {keypoints[k, 1]})"
        )


def validate(contents: DatabaseContents, label: Path) -> None:
    """One clear error for the first problem that would make refinement meaningless or crash."""
    check_not_empty(label, len(contents.images), (len(k) for k in contents.keypoints.values()))
    for im in contents.images:
        check_image_keypoints(im, contents.keypoints[im.image_id], label)
    counts = {im.image_id: len(contents.keypoints[im.image_id]) for im in contents.images}
    for i, j, m in contents.pairs:
        check_pair_matches(i, j, m, counts, label)


def check_image_keypoints(im: ImageInfo, kps: np.ndarray, label: Path) -> None:
    """One clear error for a keypoint of ``im`` that is not finite or lies far outside the image."""
    check_finite_keypoints(kps, im.name, label)
    margin = FAR_OUTSIDE * max(im.width, im.height)
    outside = (
        (kps[:, 0] < -margin)
        | (kps[:, 0] > im.width + margin)
        | (kps[:, 1] < -margin)
        | (kps[:, 1] > im.height + margin)
    )
    if outside.any():
        k = int(np.flatnonzero(outside)[0])
        raise XRefineError(
            f"{label}: keypoint {k} of image {im.name!r} at ({kps[k, 0]:.2f}, {kps[k, 1]:.2f}) "
            f"is far outside the {im.width}x{im.height} image (COLMAP keypoints run from 0 to "
            "the width/height; is the camera's size that of the image the keypoints come "
            "from?)"
        )


def check_pair_matches(i: int, j: int, m: np.ndarray, counts: dict[int, int], label: Path) -> None:
    """One clear error for matches of images ``i``, ``j`` that refer to an image or keypoint the database
    lacks (``counts``: image id -> number of keypoints)."""
    for image_id, column in ((i, 0), (j, 1)):
        if image_id not in counts:
            raise XRefineError(f"{label}: matches refer to image id {image_id}, which the database lacks")
        if len(m) and (m[:, column].max() >= counts[image_id] or m[:, column].min() < 0):
            raise XRefineError(
                f"{label}: matches of images {i} and {j} refer to keypoint "
                f"{int(m[:, column].max())} of image {image_id}, which has {counts[image_id]}"
            )


def write_keypoints(path: Path, keypoints: dict[int, np.ndarray]) -> None:
    """Replace the keypoints of the given images in ``path``, in one transaction; counts and order kept.

    Written with ``sqlite3``, as COLMAP stores them (rows, cols, row-major float32 blob), so that the file
    keeps its own schema: pycolmap would bring an older database (COLMAP 3.8) to COLMAP 4's."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("BEGIN IMMEDIATE")
        for image_id, kps in keypoints.items():
            kps = np.ascontiguousarray(kps, np.float32)
            updated = conn.execute(
                "UPDATE keypoints SET rows = ?, cols = ?, data = ? WHERE image_id = ?",
                (kps.shape[0], kps.shape[1], kps.tobytes(), int(image_id)),
            ).rowcount
            if updated != 1:
                raise RuntimeError(f"{path}: image {image_id} has no keypoints row to update")
        conn.execute("COMMIT")
    finally:
        conn.close()


def create_database(
    path: Path,
    cameras: list[pycolmap.Camera],
    images: list[tuple[int, str, int]],
    keypoints: dict[int, np.ndarray],
    matches: dict[tuple[int, int], np.ndarray] | None = None,
    verified: dict[tuple[int, int], np.ndarray] | None = None,
    descriptors: dict[int, np.ndarray] | None = None,
) -> None:
    """A new COLMAP database from arrays: ``images`` as (image id, name, camera id); one trivial rig per
    camera and one frame per image (pycolmap 4.2 needs both before the images); ``verified`` matches are
    written as CALIBRATED two-view geometries (an UNDEFINED configuration is skipped by COLMAP);
    ``descriptors`` are uint8 [N, D] arrays, stored as SIFT descriptors."""
    path = Path(path)
    if path.exists():
        raise XRefineError(f"{path}: already exists (refusing to overwrite)")
    with open_database(path) as db:
        for camera in cameras:
            db.write_camera(camera, use_camera_id=True)
            rig = pycolmap.Rig(rig_id=camera.camera_id)
            rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera.camera_id))
            db.write_rig(rig, use_rig_id=True)
        for image_id, name, camera_id in images:
            frame = pycolmap.Frame()
            frame.frame_id, frame.rig_id = image_id, camera_id
            frame.add_data_id(
                pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id), image_id)
            )
            db.write_frame(frame, use_frame_id=True)
            db.write_image(
                pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id, frame_id=image_id),
                use_image_id=True,
            )
        with pycolmap.DatabaseTransaction(db):
            for image_id, kps in keypoints.items():
                db.write_keypoints(image_id, np.ascontiguousarray(kps, np.float32))
            for image_id, desc in (descriptors or {}).items():
                db.write_descriptors(
                    image_id,
                    pycolmap.FeatureDescriptors(
                        pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(desc, np.uint8)
                    ),
                )
            for (i, j), m in (matches or {}).items():
                db.write_matches(i, j, np.ascontiguousarray(m, np.uint32))
            for (i, j), m in (verified or {}).items():
                db.write_two_view_geometry(
                    i,
                    j,
                    pycolmap.TwoViewGeometry(
                        inlier_matches=np.ascontiguousarray(m, np.uint32),
                        config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                    ),
                )


def create_database_from_reconstruction(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """An empty database holding the reconstruction's cameras (with prior focal length), rigs, frames and
    images, with their ids: known-pose triangulation needs the database's ids to be the reconstruction's."""
    path.unlink(missing_ok=True)
    with open_database(path) as db:
        for camera in reconstruction.cameras.values():
            camera.has_prior_focal_length = True
            db.write_camera(camera, use_camera_id=True)
        for rig in reconstruction.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in reconstruction.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in reconstruction.images.values():
            db.write_image(image, use_image_id=True)
