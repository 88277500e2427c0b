"""hloc-layout test files written the way hloc writes them (not with the code under test)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from xrefine_sfm.sfm.features import extract_features
from xrefine_sfm.sfm.matching import exhaustive_pairs, match_mutual_nn


@dataclass
class HlocFiles:
    features: Path
    matches: Path
    pairs: Path
    image_dir: Path
    names: list[str]


def hloc_pair(name0: str, name1: str, separator: str = "/") -> str:
    return name0.replace("/", "-") + separator + name1.replace("/", "-")


def write_hloc_files(
    scene: Path, out: Path, reverse_every: int = 0, legacy: bool = False, as_half: bool = False
) -> HlocFiles:
    """SIFT features (hloc convention: COLMAP - 0.5) of an ETH3D-layout scene, mutual-NN matches of every
    pair, with hloc SIFT's ``scales`` and ``oris`` (degrees); with ``reverse_every`` k, every k-th pair is stored as (name1, name0); ``legacy``: 'a_b' groups;
    ``as_half``: keypoints, scores and descriptors as float16 (hloc's default ``as_half=True``)."""
    out.mkdir(parents=True, exist_ok=True)
    image_dir = scene / "images"
    names = sorted(str(p.relative_to(image_dir)) for p in image_dir.glob("**/*.JPG"))
    feats = extract_features(image_dir, names, "sift", max_edge=1600, quiet=True)
    features, matches, pairs = out / "features.h5", out / "matches.h5", out / "pairs.txt"
    with h5py.File(features, "w") as f:
        for name in names:
            g = f.create_group(name)
            dtype = np.float16 if as_half else np.float32
            kp = g.create_dataset("keypoints", data=(feats[name].keypoints[:, :2] - 0.5).astype(dtype))
            kp.attrs["uncertainty"] = 1.0
            g.create_dataset("scores", data=feats[name].keypoints[:, 2].astype(dtype))
            g.create_dataset("scales", data=feats[name].keypoints[:, 2].astype(dtype))
            g.create_dataset("oris", data=np.rad2deg(feats[name].keypoints[:, 3]).astype(dtype))
            g.create_dataset("descriptors", data=feats[name].descriptors.T.astype(dtype))
            height, width = cv2.imread(str(image_dir / name)).shape[:2]
            g.create_dataset("image_size", data=np.array([width, height]))
    pair_list = exhaustive_pairs(names)
    pairs.write_text("".join(f"{a} {b}\n" for a, b in pair_list))
    with h5py.File(matches, "w") as f:
        for k, (a, b) in enumerate(pair_list):
            m, s = match_mutual_nn(feats[a].descriptors, feats[b].descriptors)
            if reverse_every and k % reverse_every == 0:  # the same matches, stored from b's side
                a, b, m = b, a, m[:, ::-1]
            matches0 = np.full(len(feats[a].keypoints), -1, np.int16)
            scores0 = np.zeros(len(feats[a].keypoints), np.float16)
            matches0[m[:, 0]] = m[:, 1]
            scores0[m[:, 0]] = (s + 1) / 2
            g = f.create_group(hloc_pair(a, b, "_" if legacy else "/"))
            g.create_dataset("matches0", data=matches0)
            g.create_dataset("matching_scores0", data=scores0)
    return HlocFiles(features, matches, pairs, image_dir, names)


def write_hloc_arrays(
    out: Path, image_dir: Path, keypoints: dict[str, np.ndarray], matches: dict[tuple[str, str], np.ndarray]
) -> HlocFiles:
    """hloc files of given COLMAP keypoints [N, 2+] (stored - 0.5, as hloc does) and matches [M, 2] per pair."""
    out.mkdir(parents=True, exist_ok=True)
    features, matches_path, pairs = out / "features.h5", out / "matches.h5", out / "pairs.txt"
    with h5py.File(features, "w") as f:
        for name, kps in keypoints.items():
            f.create_group(name).create_dataset("keypoints", data=(kps[:, :2] - 0.5).astype(np.float32))
    with h5py.File(matches_path, "w") as f:
        for (a, b), m in matches.items():
            matches0 = np.full(len(keypoints[a]), -1, np.int32)
            matches0[m[:, 0]] = m[:, 1]
            f.create_group(hloc_pair(a, b)).create_dataset("matches0", data=matches0)
    pairs.write_text("".join(f"{a} {b}\n" for a, b in matches))
    return HlocFiles(features, matches_path, pairs, image_dir, sorted(keypoints))
