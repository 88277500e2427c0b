"""Shared fixtures. Reference material (official checkpoints, golden vectors) is found through
XREFINE_REFERENCE_DIR; with XREFINE_REQUIRE_REFERENCE=1 (set by .ci/run) its absence fails instead of skipping."""

from __future__ import annotations

import importlib.util
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2  # (before pycolmap, always)
import numpy as np
import pycolmap
import pytest

OFFICIAL_CHECKPOINTS = {
    "small_general": "xrefine_small_general.pth",
    "small_aos": "xrefine_small_general_adjust_only_second_keypoint.pth",
    "large_general": "xrefine_large_general.pth",
    "large_aos": "xrefine_large_general_adjust_only_second_keypoint.pth",
}
# Fixtures that render an ETH3D-layout scene (ray casting, seconds to minutes): their tests are marked
# `renders`, which `make test-fast` leaves out.
RENDERING_FIXTURES = {"synthetic_scene_small", "synthetic_scene_outdoor", "synthetic_scene"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if RENDERING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.renders)


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    value = os.environ.get("XREFINE_REFERENCE_DIR")
    path = Path(value) if value else None
    if path is None or not (path / "weights").is_dir() or not (path / "golden").is_dir():
        message = f"XREFINE_REFERENCE_DIR={value!r} does not hold weights/ and golden/"
        if os.environ.get("XREFINE_REQUIRE_REFERENCE") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def load_pipeline():
    """``load_pipeline("name")``: the module ``pipelines/name.py`` (the folder is scripts, not a package)."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).resolve().parents[1] / "pipelines" / f"{name}.py"
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up there
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def official_weights(reference_dir: Path) -> dict[str, Path]:
    """Model key (as used in the golden files) -> official checkpoint path."""
    return {key: reference_dir / "weights" / name for key, name in OFFICIAL_CHECKPOINTS.items()}


@pytest.fixture(scope="session")
def synthetic_scene_small(tmp_path_factory) -> Path:
    """A small rendered indoor scene in ETH3D layout (5 images, 480 px), shared by the whole test run."""
    from xrefine_sfm.synthetic import generate_scene

    return Path(
        generate_scene(
            tmp_path_factory.mktemp("scenes") / "indoor_small",
            preset="indoor",
            num_images=5,
            width=480,
            seed=11,
            quiet=True,
        )
    )


@pytest.fixture(scope="session")
def synthetic_scene_outdoor(tmp_path_factory) -> Path:
    """A small rendered outdoor (facade) scene in ETH3D layout (5 images, 480 px, 0.3 degree scans)."""
    from xrefine_sfm.synthetic import generate_scene

    return Path(
        generate_scene(
            tmp_path_factory.mktemp("scenes") / "outdoor_small",
            preset="outdoor",
            num_images=5,
            width=480,
            seed=12,
            quiet=True,
            scan_step_deg=0.3,
        )
    )


@pytest.fixture(scope="session", params=["indoor", "outdoor"])
def synthetic_scene(request) -> Path:
    """Each small synthetic scene in turn: the indoor one, then the outdoor one."""
    return request.getfixturevalue(
        "synthetic_scene_small" if request.param == "indoor" else "synthetic_scene_outdoor"
    )


# --- rendered planar scenes with known homographies (refinement tests) ------------------------------------


@dataclass
class PlanarScene:
    """Views of a textured plane: image ``i`` sees texture point u at ``homographies[i] @ u`` (COLMAP pixels,
    corner of the top-left pixel at 0), so every true correspondence is known exactly."""

    database: Path
    image_dir: Path
    homographies: dict[int, np.ndarray]
    keypoints: dict[int, np.ndarray]  # as written to the database
    names: dict[int, str]

    def transfer(self, src: int, xy: np.ndarray, dst: int) -> np.ndarray:
        """Where points ``xy`` [N, 2] of image ``src`` truly are in image ``dst``."""
        h = self.homographies[dst] @ np.linalg.inv(self.homographies[src])
        p = np.c_[np.asarray(xy, np.float64), np.ones(len(xy))] @ h.T
        return p[:, :2] / p[:, 2:]

    def copy_to(self, folder: Path) -> PlanarScene:
        """The same scene with its own copy of the database (the images are shared, read-only)."""
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / self.database.name
        shutil.copyfile(self.database, target)
        return PlanarScene(target, self.image_dir, self.homographies, self.keypoints, self.names)


def _view_homography(
    rng: np.random.Generator, width: int, height: int, texture_size: int, zoom: float, angle: float | None
) -> np.ndarray:
    """Texture (COLMAP px) -> view (COLMAP px): rotation (``angle`` radians, else a random one within 0.2),
    zoom, mild perspective, a shift of a few pixels."""
    drawn = rng.uniform(-0.2, 0.2)  # drawn either way: the other draws stay as they were
    angle = drawn if angle is None else angle
    c, s = np.cos(angle) * zoom, np.sin(angle) * zoom
    centre = np.array([[1, 0, -texture_size / 2], [0, 1, -texture_size / 2], [0, 0, 1]])
    perspective = np.array([[1, 0, 0], [0, 1, 0], [*rng.uniform(-3e-4, 3e-4, 2), 1]])
    rotate = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    place = np.array(
        [[1, 0, width / 2 + rng.uniform(-5, 5)], [0, 1, height / 2 + rng.uniform(-5, 5)], [0, 0, 1]]
    )
    return place @ rotate @ perspective @ centre


def render_view(
    texture: np.ndarray, homography: np.ndarray, width: int, height: int, supersample: int = 4
) -> np.ndarray:
    """Area-averaged rendering: warp at ``supersample`` x resolution, then average each block into one pixel."""
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
    from_cv = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    scale = np.diag([supersample, supersample, 1.0])
    warp = to_cv @ scale @ homography @ from_cv
    big = cv2.warpPerspective(
        texture,
        warp,
        (width * supersample, height * supersample),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)


def _sift_keypoints(image: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT as COLMAP stores it: 6 columns (x, y, affine a11 a12 a21 a22), +0.5 for COLMAP's origin."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    found, desc = cv2.SIFT_create(nfeatures=limit).detectAndCompute(gray, None)
    xy = np.array([k.pt for k in found], np.float64) + 0.5
    scale = np.array([k.size / 2 for k in found])
    angle = np.deg2rad([k.angle for k in found])
    affine = np.stack(
        [scale * np.cos(angle), -scale * np.sin(angle), scale * np.sin(angle), scale * np.cos(angle)], 1
    )
    return np.c_[xy, affine].astype(np.float32), np.clip(desc, 0, 255).astype(np.uint8)


def build_planar_scene(
    root: Path,
    detector: str = "grid",
    num_views: int = 5,
    width: int = 400,
    height: int = 300,
    noise: float = 1.0,
    zooms: tuple[float, ...] | None = None,
    seed: int = 0,
    angles: tuple[float, ...] | None = None,
) -> PlanarScene:
    """A COLMAP database + PNG images of a textured plane.

    ``grid``: detections of Shi-Tomasi corners of the texture with ``noise`` px Gaussian noise, quantised to
    pixel centres (as SuperPoint or XFeat produce), 2 columns, plus untracked keypoints; matched exactly.
    ``sift``: OpenCV SIFT keypoints (6 columns) and descriptors, matched by the true homography (<= 1.5 px,
    mutual nearest), then moved by ``noise`` px Gaussian noise (SIFT on these clean renders is within ~0.15 px,
    far better than on real photos). Verified matches drop ~10% at random, raw matches add ~5% wrong ones.
    ``zooms`` and ``angles`` (radians, in the image plane) fix each view's zoom and rotation.
    """
    from scipy.spatial import cKDTree
    from skimage.data import immunohistochemistry

    from xrefine_sfm.colmap.database import create_database

    rng = np.random.default_rng(seed)
    texture = cv2.resize(immunohistochemistry(), (1024, 1024), interpolation=cv2.INTER_CUBIC)
    zooms = zooms or tuple(rng.uniform(0.45, 0.6, num_views))
    image_dir = root / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    ids = list(range(1, num_views + 1))
    homographies = {
        i: _view_homography(rng, width, height, texture.shape[0], zooms[k], angles and angles[k])
        for k, i in enumerate(ids)
    }
    names = {i: f"view_{i:02d}.png" for i in ids}
    views = {i: render_view(texture, homographies[i], width, height) for i in ids}
    for i in ids:
        cv2.imwrite(str(image_dir / names[i]), cv2.cvtColor(views[i], cv2.COLOR_RGB2BGR))
    keypoints, descriptors, point_of = {}, {}, {}
    if detector == "grid":
        gray = cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY)
        corners = cv2.goodFeaturesToTrack(gray, 400, 0.01, 12).reshape(-1, 2) + 0.5
        for i in ids:
            true = _apply(homographies[i], corners)
            visible = np.flatnonzero(
                (true[:, 0] > 8) & (true[:, 0] < width - 8) & (true[:, 1] > 8) & (true[:, 1] < height - 8)
            )
            detected = np.floor(true[visible] + rng.normal(0, noise, (len(visible), 2))) + 0.5
            extra = np.floor(rng.uniform((0, 0), (width, height), (40, 2))) + 0.5
            kps = np.r_[detected, extra]
            perm = rng.permutation(len(kps))
            keypoints[i] = kps[perm].astype(np.float32)
            point_of[i] = np.r_[visible, np.full(len(extra), -1)][perm]  # scene point of each keypoint
    elif detector == "sift":
        for i in ids:
            keypoints[i], descriptors[i] = _sift_keypoints(views[i], 600)
        clean = {i: kps.copy() for i, kps in keypoints.items()}  # matched by their true positions
        for i in ids:
            moved = keypoints[i][:, :2] + rng.normal(0, noise, (len(keypoints[i]), 2))
            keypoints[i][:, :2] = np.clip(moved, 0, (width, height))
    else:
        raise ValueError(detector)
    verified, raw = {}, {}
    for a in ids:
        for b in ids:
            if a >= b:
                continue
            if detector == "grid":
                common = np.intersect1d(point_of[a][point_of[a] >= 0], point_of[b][point_of[b] >= 0])
                ia = np.array([np.flatnonzero(point_of[a] == p)[0] for p in common], np.int64)
                ib = np.array([np.flatnonzero(point_of[b] == p)[0] for p in common], np.int64)
            else:
                projected = _apply(homographies[b] @ np.linalg.inv(homographies[a]), clean[a][:, :2])
                dist, ib = cKDTree(clean[b][:, :2]).query(projected)
                back = cKDTree(projected).query(clean[b][ib, :2])[1]
                ia = np.flatnonzero((dist < 1.5) & (back == np.arange(len(ib))))
                ib = ib[ia]
            keep = rng.random(len(ia)) > 0.1
            m = np.c_[ia[keep], ib[keep]]
            verified[(a, b)] = m
            num_wrong = len(m) // 20 + 1
            wrong = np.c_[
                rng.integers(0, len(keypoints[a]), num_wrong), rng.integers(0, len(keypoints[b]), num_wrong)
            ]
            raw[(a, b)] = np.r_[m, wrong]
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500.0, width, height)
    database = root / "database.db"
    create_database(
        database,
        [camera],
        [(i, names[i], 1) for i in ids],
        keypoints,
        matches=raw,
        verified=verified,
        descriptors=descriptors or None,
    )
    return PlanarScene(database, image_dir, homographies, keypoints, names)


def _apply(homography: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.c_[np.asarray(xy, np.float64), np.ones(len(xy))] @ homography.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="session")
def make_planar_scene(tmp_path_factory):
    """``make_planar_scene(detector, **options)``: a new scene (see ``build_planar_scene``) in its own folder."""
    return lambda detector="grid", **options: build_planar_scene(
        tmp_path_factory.mktemp(f"planar_{detector}"), detector, **options
    )


@pytest.fixture(scope="session")
def grid_scene(tmp_path_factory) -> PlanarScene:
    """5 views, pixel-quantised corner detections with 1 px noise (2 columns)."""
    return build_planar_scene(tmp_path_factory.mktemp("planar_grid"), "grid", seed=1)


@pytest.fixture(scope="session")
def sift_scene(tmp_path_factory) -> PlanarScene:
    """5 views, OpenCV SIFT keypoints (6 columns, as detected) and descriptors."""
    return build_planar_scene(tmp_path_factory.mktemp("planar_sift"), "sift", noise=0.0, seed=2)


@pytest.fixture
def grid_db(grid_scene, tmp_path) -> PlanarScene:
    """A private copy of the grid scene's database, free to modify."""
    return grid_scene.copy_to(tmp_path / "db")


@pytest.fixture(scope="session")
def default_weights() -> Path:
    """The shipped second-only network's file, what ``refine`` uses without ``--weights``: it is in every
    clone, so tests of the engine, hloc, runner and CLI need no reference dir (only parity tests do)."""
    from xrefine_sfm.network.weights import shipped_weights
    from xrefine_sfm.refinement.engine import DEFAULT_WEIGHTS

    return shipped_weights()[DEFAULT_WEIGHTS]


@pytest.fixture(scope="session")
def default_model(default_weights: Path):
    """The shipped default network, loaded once per test run."""
    from xrefine_sfm.network.weights import load_weights

    return load_weights(default_weights)


@dataclass
class DatabaseDump:
    """Everything refinement could touch, read from a copy (pycolmap writes to files it opens)."""

    images: dict[int, str]
    keypoints: dict[int, np.ndarray]
    descriptors: dict[int, np.ndarray]
    matches: dict[int, np.ndarray]
    verified: dict[int, np.ndarray]


def dump_database(path: Path, scratch: Path) -> DatabaseDump:
    scratch.mkdir(parents=True, exist_ok=True)
    copy = scratch / f"dump_{len(list(scratch.iterdir()))}.db"
    shutil.copyfile(path, copy)
    with pycolmap.Database.open(copy) as db:
        images = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, matches = db.read_all_matches()
        tvg_ids, tvgs = db.read_two_view_geometries()
        return DatabaseDump(
            images=images,
            keypoints={i: db.read_keypoints(i) for i in images},
            descriptors={
                i: np.asarray(db.read_descriptors(i).data) for i in images if db.exists_descriptors(i)
            },
            matches={p: np.asarray(m) for p, m in zip(pair_ids, matches)},
            verified={p: np.asarray(g.inlier_matches) for p, g in zip(tvg_ids, tvgs)},
        )


@pytest.fixture
def read_db(tmp_path):
    """``read_db(path) -> DatabaseDump`` without modifying ``path``."""
    return lambda path: dump_database(Path(path), tmp_path / "dumps")


@pytest.fixture
def same_keypoints(read_db):
    """``same_keypoints(a, b) -> bool``: the two databases hold identical keypoints, image by image."""
    return lambda a, b: all(
        np.array_equal(x, y) for x, y in zip(read_db(a).keypoints.values(), read_db(b).keypoints.values())
    )
