"""hloc's feature and match files, and their import into a COLMAP database.

hloc's conventions, which this module follows:
- ``features.h5``: one group per image name (a name with slashes is a nested group) holding ``keypoints``
  [N, 2] with the centre of the top-left pixel at (0, 0), and optionally ``scores``, ``descriptors``,
  ``image_size`` (w, h) and attributes such as ``keypoints.attrs['uncertainty']``; hloc's SIFT adds ``scales``
  (COLMAP's, in pixels of the original image) and ``oris`` (degrees). COLMAP puts (0, 0) at the pixel's
  top-left corner, so keypoints gain 0.5 on import and lose it on export; with scales and orientations they
  are imported as COLMAP's 4 columns (x, y, scale, orientation in radians), so that the refinement's scale
  check applies as in a COLMAP database.
- ``matches.h5``: one group per pair holding ``matches0`` [N0] (index into image 1, -1 = unmatched) and
  optionally ``matching_scores0``. The pair's group is ``a/b`` with a, b the image names with '/' replaced
  by '-' (a nested group); older files used ``a_b``. A pair may be stored in either order: a reversed group's
  matches are swapped on reading.
- the pairs file: one "name0 name1" per line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap

from .. import XRefineError, logger
from ..network.images import READ_FLAGS
from .database import check_finite_keypoints, open_database

HLOC_TO_COLMAP = 0.5  # added to hloc keypoints to get COLMAP's


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's group name of a pair; ``separator='_'`` gives the legacy (flat) name."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def find_pair(matches: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """(group name, stored reversed) of a pair as hloc looks it up: current name in both orders, then the
    legacy name in both orders; None when the file has none of them."""
    for separator in ("/", "_"):
        for key, reverse in (
            (names_to_pair(name0, name1, separator), False),
            (names_to_pair(name1, name0, separator), True),
        ):
            if key in matches and isinstance(matches[key], h5py.Group):
                return key, reverse
    return None


def to_colmap(keypoints: np.ndarray) -> np.ndarray:
    """hloc keypoints [N, 2] -> COLMAP float32 (one rounding, as hloc's float32 ``kp + 0.5``)."""
    return (np.asarray(keypoints, np.float64) + HLOC_TO_COLMAP).astype(np.float32)


def to_hloc(keypoints: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """COLMAP keypoints [N, 2] -> hloc ``dtype`` (exact for float32 values >= 0.5)."""
    return (np.asarray(keypoints, np.float64) - HLOC_TO_COLMAP).astype(dtype)


def read_pairs(path: Path) -> list[tuple[str, str]]:
    """The pairs file's pairs in order, without self pairs and repeats (in either order), as hloc imports."""
    path = Path(path)
    if not path.is_file():
        raise XRefineError(f"{path}: pairs file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError as err:
        raise XRefineError(f"{path}: not a text pairs file (byte {err.start} is not UTF-8)") from None
    pairs, seen = [], set()
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        names = line.split()
        if len(names) != 2:
            raise XRefineError(f"{path}: line {number} is not 'name0 name1': {line.strip()[:80]!r}")
        key = tuple(sorted(names))
        if names[0] != names[1] and key not in seen:
            seen.add(key)
            pairs.append((names[0], names[1]))
    return pairs


def open_h5(path: Path, what: str) -> h5py.File:
    """An hloc file opened read-only (the inputs are never modified)."""
    path = Path(path)
    if not path.is_file():
        raise XRefineError(f"{path}: {what} file not found")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise XRefineError(f"{path}: not an HDF5 {what} file ({err})") from None


def read_keypoints(features: h5py.File, name: str) -> np.ndarray:
    """[N, 2] keypoints of ``name`` in hloc's convention, in the file's dtype."""
    group = features.get(name)
    if not isinstance(group, h5py.Group) or not isinstance(group.get("keypoints"), h5py.Dataset):
        raise XRefineError(
            f"{features.filename}: no keypoints for image {name!r} (missing group {name}/keypoints)"
        )
    keypoints = group["keypoints"][()]
    if keypoints.ndim != 2 or keypoints.shape[1] != 2 or keypoints.dtype.kind != "f":
        raise XRefineError(
            f"{features.filename}: {name}/keypoints is {keypoints.dtype} of shape "
            f"{keypoints.shape}, expected N x 2 floats"
        )
    check_finite_keypoints(keypoints, name, features.filename)
    return keypoints


def read_shapes(features: h5py.File, name: str, num: int) -> np.ndarray | None:
    """[N, 2] float32 (scale, orientation in radians) of ``name``'s keypoints from hloc's ``scales`` and
    ``oris`` (degrees); None when the file has not both, one value per keypoint."""
    group = features[name]
    values = [group.get(key) for key in ("scales", "oris")]
    if not all(isinstance(v, h5py.Dataset) and v.shape == (num,) for v in values):
        return None
    scales, oris = (v[()].astype(np.float32) for v in values)
    return np.stack([scales, np.deg2rad(oris)], axis=1)


def keypoint_noise(features: h5py.File, name: str) -> float:
    """hloc's detection noise of an image's keypoints (``uncertainty`` attribute, 1.0 when absent)."""
    return float(features[name]["keypoints"].attrs.get("uncertainty", 1.0))


def image_size(features: h5py.File, name: str, image_dir: Path) -> tuple[int, int]:
    """(width, height): the features' ``image_size`` when stored, else the image file's own."""
    stored = features[name].get("image_size")
    if isinstance(stored, h5py.Dataset) and stored.size == 2:
        width, height = (int(v) for v in stored[()].ravel())
        return width, height
    path = Path(image_dir) / name
    image = cv2.imread(str(path), READ_FLAGS)
    if image is None:
        raise XRefineError(f"{path}: cannot read the image (needed for its size)")
    return image.shape[1], image.shape[0]


def read_matches(
    matches: h5py.File, name0: str, name1: str, num0: int, num1: int, min_match_score: float | None = None
) -> np.ndarray:
    """[M, 2] int64 matches (index in image 0, index in image 1) of a pair, optionally score-filtered."""
    found = find_pair(matches, name0, name1)
    if found is None:
        raise XRefineError(
            f"{matches.filename}: no group for the pair {name0} {name1} (looked for "
            f"{names_to_pair(name0, name1)!r}, the reversed and the legacy '_' names); "
            "were the matches made with another pairs file?"
        )
    key, reverse = found
    group = matches[key]
    if not isinstance(group.get("matches0"), h5py.Dataset):
        raise XRefineError(f"{matches.filename}: pair group {key!r} has no matches0 dataset")
    matches0 = group["matches0"][()].astype(np.int64).ravel()
    first, second = (num1, num0) if reverse else (num0, num1)
    if len(matches0) != first or matches0.max(initial=-1) >= second:
        raise XRefineError(
            f"{matches.filename}: {key}/matches0 has {len(matches0)} entries up to "
            f"{matches0.max(initial=-1)}, but the images have {first} and {second} keypoints"
        )
    index = np.flatnonzero(matches0 > -1)
    if min_match_score is not None and isinstance(group.get("matching_scores0"), h5py.Dataset):
        scores = group["matching_scores0"][()].ravel()
        index = index[scores[index] >= min_match_score]
    pair = np.stack([index, matches0[index]], axis=1)
    return pair[:, ::-1].copy() if reverse else pair


def pairs_within(
    path: Path, pairs: list[tuple[str, str]], names: list[str], strict: bool = False
) -> list[tuple[str, str]]:
    """The pairs of the pairs file ``path`` that join two of ``names`` (the reconstruction's images). The
    others are skipped with a warning that counts them: an exhaustive pairs file names every photo, a
    reference model only those it registered (hloc itself stops with a KeyError); with ``strict`` they are
    an error naming the first."""
    known = set(names)
    outside = [p for p in pairs if p[0] not in known or p[1] not in known]
    if outside and strict:
        raise XRefineError(
            f"{path}: the pair {outside[0][0]} {outside[0][1]} names an image that is not in "
            "the reconstruction"
        )
    if outside:
        missing = sorted({n for pair in outside for n in pair} - known)
        logger.warning(
            "%s: skipped %d of its %d pairs, which name %d images the reconstruction lacks (%s%s)",
            path,
            len(outside),
            len(pairs),
            len(missing),
            ", ".join(missing[:3]),
            ", ..." if len(missing) > 3 else "",
        )
    return [p for p in pairs if p[0] in known and p[1] in known]


@dataclass
class HlocData:
    """What a database needs from hloc's files: keypoints by image name (hloc convention) and matches."""

    keypoints: dict[str, np.ndarray]
    pairs: list[tuple[str, str, np.ndarray]]  # (name0, name1, matches [M, 2])
    shapes: dict[str, np.ndarray | None]  # (scale, orientation) per keypoint (read_shapes), None: x, y only


def read_hloc(
    features: Path,
    matches: Path,
    pairs: Path,
    names: list[str] | None = None,
    min_match_score: float | None = None,
) -> HlocData:
    """Keypoints of ``names`` (default: the images of the pairs file) and the matches of every pair between
    them (pairs naming other images are left out: see ``pairs_within``)."""
    pair_list = read_pairs(pairs)
    if names is None:
        names = sorted({n for pair in pair_list for n in pair})
    known = set(names)
    pair_list = [p for p in pair_list if p[0] in known and p[1] in known]
    with open_h5(features, "features") as feats:
        keypoints = {name: read_keypoints(feats, name) for name in names}
        shapes = {name: read_shapes(feats, name, len(kps)) for name, kps in keypoints.items()}
    with open_h5(matches, "matches") as hmatches:
        found = [
            (a, b, read_matches(hmatches, a, b, len(keypoints[a]), len(keypoints[b]), min_match_score))
            for a, b in pair_list
        ]
    return HlocData(keypoints, found, shapes)


def import_into_database(database: Path, id_by_name: dict[str, int], data: HlocData) -> int:
    """Write the keypoints (+0.5; with their scale and orientation when known) and non-empty matches into a
    database that already holds the images; returns the number of pairs with matches."""
    num_pairs = 0
    with open_database(database) as db:
        with pycolmap.DatabaseTransaction(db):
            for name, kps in data.keypoints.items():
                shape = data.shapes[name]
                db.write_keypoints(
                    id_by_name[name], to_colmap(kps) if shape is None else np.c_[to_colmap(kps), shape]
                )
            for name0, name1, pair in data.pairs:
                if len(pair):
                    db.write_matches(id_by_name[name0], id_by_name[name1], pair.astype(np.uint32))
                    num_pairs += 1
    return num_pairs
