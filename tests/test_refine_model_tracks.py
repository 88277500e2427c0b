"""Refinement along the tracks of an existing reconstruction (``refine --tracks-from``): the model's 3D points
are the tracks, mismatching models are refused, the input model is never touched, the output model has the
refined keypoints and, when asked, re-triangulated / bundle-adjusted points."""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.colmap.database import read_database
from xrefine_sfm.refinement.along_reconstruction import main as refine_model
from xrefine_sfm.refinement.tracks import MODEL_STRATEGIES, Tracks
from xrefine_sfm.sfm.reconstruction_tracks import read_observations
from xrefine_sfm.sfm.triangulation import read_reconstruction, triangulate_model


@pytest.fixture(scope="module")
def scene_model(synthetic_scene_small: Path, tmp_path_factory) -> dict:
    """SIFT database of the small synthetic scene and the model triangulated from it with the true poses."""
    from xrefine_sfm.eth3d.dataset import Scene
    from xrefine_sfm.eth3d.runner import RunConfig, build_matches_database

    root = tmp_path_factory.mktemp("model_tracks")
    scene = Scene("small", synthetic_scene_small)
    database = root / "matches.db"
    build_matches_database(scene, "sift", database, RunConfig(quiet=True))
    model = root / "sparse"
    rec = triangulate_model(read_reconstruction(scene.calibration_dir), database, scene.image_dir, model)
    assert rec.num_points3D() > 50
    return {"database": database, "model": model, "images": scene.image_dir}


def folder_digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def model_observations(model: Path) -> tuple[set[tuple[int, int]], dict[int, set[int]]]:
    """(image id, point2D index) of every observation, and the images that observe each 3D point."""
    rec = pycolmap.Reconstruction(model)
    nodes, images_of = set(), {}
    for point_id, point in rec.points3D.items():
        for element in point.track.elements:
            nodes.add((element.image_id, element.point2D_idx))
            images_of.setdefault(point_id, set()).add(element.image_id)
    return nodes, images_of


def keypoints_of(database: Path, tmp: Path) -> dict[int, np.ndarray]:
    copy = tmp / f"read_{database.name}"
    shutil.copyfile(database, copy)
    return read_database(copy, database).keypoints


@pytest.fixture(scope="module")
def refined(scene_model: dict, default_weights: Path, tmp_path_factory) -> dict:
    """One refinement along the model's tracks into a new database and a new, re-triangulated model."""
    root = tmp_path_factory.mktemp("refined")
    before = folder_digest(scene_model["model"])
    report, update = refine_model(
        scene_model["database"],
        scene_model["images"],
        scene_model["model"],
        root / "refined_model",
        output=root / "refined.db",
        reference="lowest-error",
        retriangulate=True,
        bundle_adjust=True,
        weights=default_weights,
        quiet=True,
        threads=1,
    )
    return {
        "report": report,
        "update": update,
        "database": root / "refined.db",
        "model": root / "refined_model",
        "digest_before": before,
        "root": root,
    }


def test_tracks_are_the_models_points(scene_model, refined):
    nodes, images_of = model_observations(scene_model["model"])
    tracked = {p: ims for p, ims in images_of.items() if len(ims) >= 2}
    report = refined["report"]
    assert report.tracks_from == str(scene_model["model"])
    assert report.num_tracks == len(tracked)
    assert report.keypoints_in_tracks == sum(len(ims) for ims in tracked.values())
    assert report.track_length_histogram == {
        n: sum(len(ims) == n for ims in tracked.values())
        for n in sorted({len(ims) for ims in tracked.values()})
    }
    assert report.keypoints_refined > 0
    # Only observed keypoints move (the model's image ids are the database's: same scene, same ids).
    raw, new = (
        keypoints_of(scene_model["database"], refined["root"]),
        keypoints_of(refined["database"], refined["root"]),
    )
    for image_id, kps in raw.items():
        moved = np.flatnonzero((new[image_id] != kps).any(axis=1))
        assert {(image_id, int(k)) for k in moved} <= nodes
        assert np.array_equal(new[image_id][:, 2:], kps[:, 2:])  # affine shape untouched


def test_input_model_is_untouched_and_output_has_the_refined_points(scene_model, refined):
    assert folder_digest(scene_model["model"]) == refined["digest_before"]
    out = pycolmap.Reconstruction(refined["model"])
    source = pycolmap.Reconstruction(scene_model["model"])
    assert out.num_points3D() > 0.9 * source.num_points3D()
    assert (refined["model"] / "reconstruction.ply").is_file()
    new = keypoints_of(refined["database"], refined["root"])
    for image in out.images.values():
        xy = np.array([p.xy for p in image.points2D])
        np.testing.assert_allclose(xy, new[image.image_id][: len(xy), :2], atol=1e-4)
        # poses fixed without --refine-poses
        np.testing.assert_allclose(
            image.cam_from_world().matrix(),
            source.images[image.image_id].cam_from_world().matrix(),
            atol=1e-12,
        )
    assert refined["update"].retriangulated and refined["update"].bundle_adjusted
    assert np.isfinite(refined["update"].mean_reprojection_error_output)


def test_references_have_the_lowest_cost():
    """Model strategies on hand-made costs: the minimum wins, ties go to degree then (image, keypoint) order."""
    tracks = Tracks.from_labels([1, 2, 3, 1, 2], [0, 0, 0, 5, 5], [7, 7, 7, 9, 9], [2, 2, 2, 1, 1])
    for strategy in MODEL_STRATEGIES:
        tracks.select_references(strategy, cost=np.array([0.3, 0.1, 0.2, 0.5, 0.5]))
        chosen = {
            (int(i), int(k))
            for i, k in zip(tracks.image_id[tracks.is_reference], tracks.keypoint[tracks.is_reference])
        }
        assert chosen == {(2, 0), (1, 5)}
        with pytest.raises(ValueError, match=f"the {strategy} reference needs a reconstruction's cost"):
            tracks.select_references(strategy)


def test_view_geometry_of_the_observations_is_the_rendered_truth(
    scene_model, synthetic_scene_small, tmp_path
):
    """Pixels per metre (focal / depth) and the incidence angle on the surface, checked against the rendered
    mesh: depth where the keypoint's ray meets it, normal of the mesh plane through three nearby rays."""
    from xrefine_sfm.synthetic import SceneGroundTruth

    contents = read_database(
        shutil.copyfile(scene_model["database"], tmp_path / "copy.db"), scene_model["database"]
    )
    obs = read_observations(scene_model["model"], contents)
    gt = SceneGroundTruth.load(synthetic_scene_small)
    names = {im.image_id: im.name for im in contents.images}
    ppm_ratio, cos_error = [], []
    for image_id in np.unique(obs.image_id):
        rows = np.flatnonzero(obs.image_id == image_id)
        name, xy = (
            names[int(image_id)],
            contents.keypoints[int(image_id)][obs.keypoint[rows], :2].astype(float),
        )
        camera, (R, t) = gt.camera(name), gt.cam_from_world(name)
        hit, valid = gt.unproject(name, xy)
        along_x, valid_x = gt.unproject(name, xy + [2.0, 0.0])
        along_y, valid_y = gt.unproject(name, xy + [0.0, 2.0])
        normal = np.cross(along_x - hit, along_y - hit)
        ray = hit - gt.center(name)
        cos = np.abs((normal * ray).sum(1)) / np.linalg.norm(normal, axis=1) / np.linalg.norm(ray, axis=1)
        depth = (hit @ R.T + t)[:, 2]
        ok = valid & valid_x & valid_y
        # plane-through-three-rays normals are only right away from depth edges
        ok &= np.abs(((along_x + along_y) / 2 - hit) @ R.T[:, 2]) < 0.05 * depth
        ppm_ratio.append(obs.pixels_per_metre[rows][ok] / ((camera.fx + camera.fy) / 2 / depth[ok]))
        cos_error.append(np.abs(obs.cos_incidence[rows][ok] - cos[ok]))
    ppm_ratio, cos_error = np.concatenate(ppm_ratio), np.concatenate(cos_error)
    assert len(ppm_ratio) > 100
    assert np.median(np.abs(ppm_ratio - 1)) < 0.01  # triangulated with the true poses
    assert np.median(cos_error) < 0.05  # sparse-model normals (measured 0.019; shuffled: 0.14)


def mismatching_database(source: Path, target: Path, change) -> str:
    """A copy of ``source`` with the keypoints of its first image changed by ``change``; returns its name."""
    shutil.copyfile(source, target)
    conn = sqlite3.connect(target)
    image_id, name = conn.execute("SELECT image_id, name FROM images ORDER BY image_id LIMIT 1").fetchone()
    rows, cols, data = conn.execute(
        "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)
    ).fetchone()
    kps = change(np.frombuffer(data, np.float32).reshape(rows, cols).copy())
    conn.execute(
        "UPDATE keypoints SET rows = ?, data = ? WHERE image_id = ?", (len(kps), kps.tobytes(), image_id)
    )
    conn.commit()
    conn.close()
    return name


def test_shifted_keypoints_are_refused(scene_model, default_weights, tmp_path):
    def shift(kps: np.ndarray) -> np.ndarray:
        kps[:, 0] += 0.01
        return kps

    database = tmp_path / "other.db"
    name = mismatching_database(scene_model["database"], database, shift)
    before = database.read_bytes()
    with pytest.raises(XRefineError) as err:
        refine_model(
            database,
            scene_model["images"],
            scene_model["model"],
            tmp_path / "out",
            weights=default_weights,
            quiet=True,
        )
    message = str(err.value)
    assert (
        message.startswith(f"{scene_model['model']}: image {name}: 2D point 0 is 0.01 px")
        and "\n" not in message
    )
    assert "not made from this database" in message
    assert database.read_bytes() == before and not (tmp_path / "out").exists()
    assert not database.with_name("other.db.bak").exists()


def test_model_of_other_images_is_refused(scene_model, default_weights, tmp_path):
    rec = pycolmap.Reconstruction(scene_model["model"])
    first = min(i for i in rec.reg_image_ids() if rec.images[i].num_points3D)
    rec.images[first].name = "elsewhere.jpg"
    model = tmp_path / "renamed"
    model.mkdir()
    rec.write(model)
    with pytest.raises(
        XRefineError, match=f"^{model}: image elsewhere.jpg of the model is not in the database$"
    ):
        refine_model(
            scene_model["database"],
            scene_model["images"],
            model,
            tmp_path / "out",
            output=tmp_path / "out.db",
            weights=default_weights,
            quiet=True,
        )
    assert not (tmp_path / "out.db").exists()


def test_cli_free_poses_and_refusals(scene_model, default_weights, tmp_path, capsys):
    common = [
        "refine",
        "--database",
        str(scene_model["database"]),
        "--image-path",
        str(scene_model["images"]),
        "--output",
        str(tmp_path / "out.db"),
        "--weights",
        str(default_weights),
        "--quiet",
    ]
    for strategy in MODEL_STRATEGIES:
        assert cli_main(common + ["--reference", strategy]) == 2
        assert f"--reference {strategy}: needs a reconstruction (--tracks-from)" in capsys.readouterr().err
    model = str(scene_model["model"])
    assert cli_main(common + ["--tracks-from", model, "--output-model", model, "--retriangulate"]) == 2
    assert f"the --tracks-from folder {model}" in capsys.readouterr().err
    assert cli_main(common + ["--tracks-from", model, "--bundle-adjust"]) == 2
    assert "--output-model" in capsys.readouterr().err
    assert not (tmp_path / "out.db").exists()
    out_model = tmp_path / "free"
    assert (
        cli_main(
            common
            + [
                "--tracks-from",
                model,
                "--output-model",
                str(out_model),
                "--retriangulate",
                "--bundle-adjust",
                "--refine-poses",
                "--report",
                str(tmp_path / "report.json"),
            ]
        )
        == 0
    )
    assert "bundle-adjusted with free poses" in capsys.readouterr().out
    step = json.loads((tmp_path / "report.json").read_text())["model_update"]
    assert step["output_model"] == str(out_model) and step["poses_refined"] and step["retriangulated"]
    assert step["num_points3D"] == pycolmap.Reconstruction(out_model).num_points3D()
    out, source = pycolmap.Reconstruction(out_model), pycolmap.Reconstruction(scene_model["model"])
    moved = [
        np.linalg.norm(out.images[i].projection_center() - source.images[i].projection_center())
        for i in source.reg_image_ids()
    ]
    assert 0 < max(moved) < 0.05  # poses adjusted, by little: the keypoints moved by about a pixel at most


def test_observations_of_large_image_ids_map_to_their_nodes():
    """Tracks hold int32 image ids: the (image, keypoint) key of a node is computed in int64, or image id
    300,000 x 8,000 keypoints would wrap around and every node map to one observation."""
    from xrefine_sfm.sfm.reconstruction_tracks import ModelObservations

    image = np.array([300_000, 300_001, 300_000, 300_002])
    keypoint = np.array([7999, 5, 6, 7999])
    observations = ModelObservations(
        image, keypoint, np.array([1, 1, 2, 2]), np.arange(4.0), np.full(4, np.nan), np.full(4, np.nan)
    )
    tracks, nodes = observations.tracks(set(), 2)
    assert np.array_equal(nodes.image_id, tracks.image_id) and np.array_equal(nodes.keypoint, tracks.keypoint)
    assert sorted(nodes.error.tolist()) == [0.0, 1.0, 2.0, 3.0]
