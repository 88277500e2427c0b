"""hloc-style triangulation (``xrefine-sfm triangulate-hloc``) on the synthetic ETH3D-layout scene (known
poses, exact geometry): the reference poses are kept, refinement can come first, outputs are checked before
any work, and what hloc itself writes on pycolmap 4.2.1 (UNDEFINED two-view geometries) gives no points."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from hloc_files import write_hloc_files
from xrefine_sfm import XRefineError, cli
from xrefine_sfm.colmap.database import create_database_from_reconstruction
from xrefine_sfm.colmap.hloc_files import import_into_database, read_hloc
from xrefine_sfm.refinement.hloc import refine_hloc_features
from xrefine_sfm.sfm import hloc_triangulation as pipeline
from xrefine_sfm.sfm import triangulation as tri

OUTPUTS = ["cameras.bin", "database.db", "frames.bin", "images.bin", "points3D.bin", "rigs.bin"]


@pytest.fixture(scope="module")
def files(synthetic_scene_small, tmp_path_factory):
    return write_hloc_files(synthetic_scene_small, tmp_path_factory.mktemp("hloc"))


@pytest.fixture
def command():
    """``command(*args) -> exit code`` of `xrefine-sfm triangulate-hloc`."""
    return lambda *args: cli.main(["triangulate-hloc", *map(str, args)])


def run(scene, files, sfm_dir, **kwargs):
    return pipeline.main(
        sfm_dir,
        scene / "dslr_calibration_undistorted",
        files.image_dir,
        files.pairs,
        files.features,
        files.matches,
        **kwargs,
    )


def cli_args(scene, files, sfm_dir):
    return [
        "--sfm-dir",
        sfm_dir,
        "--reference-model",
        scene / "dslr_calibration_undistorted",
        "--image-dir",
        files.image_dir,
        "--pairs",
        files.pairs,
        "--features",
        files.features,
        "--matches",
        files.matches,
    ]


def fingerprint(folder):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


@pytest.mark.parametrize(
    "variant", [{}, {"estimate_two_view_geometries": True}, {"skip_geometric_verification": True}]
)
def test_triangulates_with_known_poses(synthetic_scene_small, files, tmp_path, variant):
    rec = run(synthetic_scene_small, files, tmp_path / "sfm", **variant)
    assert rec.num_reg_images() == 5
    assert rec.num_points3D() > 50
    assert 0 < rec.compute_mean_reprojection_error() < 1.5
    assert sorted(p.name for p in (tmp_path / "sfm").iterdir()) == OUTPUTS  # no staging folder left


def test_poses_are_the_reference_ones(synthetic_scene_small, files, tmp_path):
    reference = pycolmap.Reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    rec = run(synthetic_scene_small, files, tmp_path / "sfm")
    by_name = {im.name: im for im in reference.images.values()}
    for image in rec.images.values():
        expected = by_name[image.name].cam_from_world().matrix()
        np.testing.assert_allclose(image.cam_from_world().matrix(), expected, atol=1e-9)


def test_undefined_two_view_geometries_give_no_points(synthetic_scene_small, files, tmp_path):
    """Why hloc's own triangulation.main gives 0 points on pycolmap 4.2.1: it writes the verified matches as
    two-view geometries without a configuration, which COLMAP 4.2 skips."""
    model = tri.read_reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    database = tmp_path / "hloc.db"
    create_database_from_reconstruction(model, database)
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    data = read_hloc(files.features, files.matches, files.pairs, sorted(id_by_name))
    import_into_database(database, id_by_name, data)
    with pycolmap.Database.open(database) as db:
        for name0, name1, pair in data.pairs:
            db.write_two_view_geometry(
                id_by_name[name0],
                id_by_name[name1],
                pycolmap.TwoViewGeometry(inlier_matches=pair.astype(np.uint32)),
            )
    undefined = tri.triangulate_model(model, database, files.image_dir, tmp_path / "undefined")
    assert undefined.num_points3D() == 0
    calibrated = run(synthetic_scene_small, files, tmp_path / "sfm", skip_geometric_verification=True)
    assert calibrated.num_points3D() > 50


def test_hloc_works_with_estimated_two_view_geometries(synthetic_scene_small, files, tmp_path):
    """hloc's estimate_two_view_geometries=True path (its matches verified by pycolmap.verify_matches, which
    writes configured geometries) does give points on pycolmap 4.2.1, and docs/hloc.md says exactly that."""
    model = tri.read_reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    database = tmp_path / "hloc.db"
    create_database_from_reconstruction(model, database)
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    import_into_database(database, id_by_name, read_hloc(files.features, files.matches, files.pairs))
    pycolmap.verify_matches(
        database, files.pairs, options={"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1}}
    )
    assert tri.triangulate_model(model, database, files.image_dir, tmp_path / "estimated").num_points3D() > 50
    doc = " ".join((Path(__file__).parents[1] / "docs" / "hloc.md").read_text().split())
    assert "| `estimate_two_view_geometries=True` | 322 raw, 325 refined | 307 |" in doc
    assert "| default (known-pose verification) | **0** | **0** |" in doc
    assert "whatever the features file: it" not in doc  # the old, wrong "always 0 points"


def test_refine_then_triangulate(synthetic_scene_small, files, default_model, tmp_path):
    raw = run(synthetic_scene_small, files, tmp_path / "raw")
    refined = run(synthetic_scene_small, files, tmp_path / "refined", refine=True, model=default_model)
    written = sorted(p.name for p in (tmp_path / "refined").iterdir())
    assert written == sorted(OUTPUTS + ["refined_features.h5"])
    assert refined.num_points3D() > 50
    assert 0 < refined.compute_mean_reprojection_error() < 1.5
    with h5py.File(files.features) as a, h5py.File(tmp_path / "refined" / "refined_features.h5") as b:
        assert any((a[n]["keypoints"][()] != b[n]["keypoints"][()]).any() for n in files.names)
    assert raw.num_points3D() > 50


def test_pair_outside_the_model_is_refused_with_strict_pairs(synthetic_scene_small, files, tmp_path):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(files.pairs.read_text() + f"{files.names[0]} other/IMG.JPG\n")
    with pytest.raises(XRefineError, match=r"pairs\.txt: the pair .* other/IMG\.JPG names an image that is"):
        pipeline.main(
            tmp_path / "sfm",
            synthetic_scene_small / "dslr_calibration_undistorted",
            files.image_dir,
            pairs,
            files.features,
            files.matches,
            refine=True,
            strict_pairs=True,
        )
    assert not (tmp_path / "sfm").exists()


def model_without_last_image(scene, tmp_path):
    """The scene's model without its last image: as a reference model made by SfM that did not register
    every photo of an exhaustive pairs file."""
    model = tmp_path / "model"
    shutil.copytree(scene / "dslr_calibration_undistorted", model)
    lines = (model / "images.txt").read_text().splitlines(keepends=True)
    (model / "images.txt").write_text("".join(lines[:-2]))  # two lines per image
    assert len(pycolmap.Reconstruction(model).images) == 4
    return model


def test_pairs_naming_images_the_model_lacks_are_skipped(synthetic_scene_small, files, tmp_path, caplog):
    model = model_without_last_image(synthetic_scene_small, tmp_path)
    caplog.set_level("WARNING", logger="xrefine_sfm")
    rec = pipeline.main(tmp_path / "sfm", model, files.image_dir, files.pairs, files.features, files.matches)
    assert rec.num_reg_images() == 4 and rec.num_points3D() > 50
    missing = files.names[-1]
    assert (
        f"{files.pairs}: skipped 4 of its 10 pairs, which name 1 images the reconstruction lacks ({missing})"
        in (caplog.text)
    )


def test_refine_is_refine_hloc_with_the_same_files(synthetic_scene_small, files, default_model, tmp_path):
    """--refine refines as refine-hloc with the same --features, --matches and --pairs: all pairs, also those
    of the image the model lacks, so the refined file is the one a user would get from refine-hloc; but
    with the moves not capped (known poses: no registration is at stake)."""
    model = model_without_last_image(synthetic_scene_small, tmp_path)
    pipeline.main(
        tmp_path / "sfm",
        model,
        files.image_dir,
        files.pairs,
        files.features,
        files.matches,
        refine=True,
        model=default_model,
    )
    alone = tmp_path / "alone.h5"
    refine_hloc_features(
        files.features,
        files.matches,
        files.pairs,
        files.image_dir,
        alone,
        model=default_model,
        quiet=True,
        max_shift=None,
    )
    moves = []
    with (
        h5py.File(alone) as a,
        h5py.File(tmp_path / "sfm" / "refined_features.h5") as b,
        h5py.File(files.features) as raw,
    ):
        for name in files.names:
            np.testing.assert_array_equal(a[name]["keypoints"][()], b[name]["keypoints"][()])
            moves.append(np.hypot(*(b[name]["keypoints"][()] - raw[name]["keypoints"][()]).T))
    assert np.concatenate(moves).max() > 1.0  # moves beyond refine-hloc's default cap were kept
    assert (tmp_path / "sfm" / "refined_features.h5").stat().st_mode & 0o777 == 0o666 & ~current_umask()


def current_umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


@pytest.mark.parametrize("refine", [False, True])
def test_steps_are_numbered_in_order_and_name_final_paths(
    synthetic_scene_small, files, default_model, tmp_path, caplog, refine
):
    caplog.set_level("INFO", logger="xrefine_sfm")
    sfm_dir = tmp_path / "sfm"
    run(synthetic_scene_small, files, sfm_dir, refine=refine, model=default_model)
    steps = [m.split(":")[0] for m in caplog.messages if re.match(r"\d/\d: ", m)]
    assert steps == (["1/3", "2/3", "3/3"] if refine else ["1/2", "2/2"])
    assert not any(".triangulate-hloc." in m for m in caplog.messages)
    if refine:
        assert f"into {sfm_dir / 'refined_features.h5'}" in caplog.messages[0]


def test_hloc_spellings_are_accepted(synthetic_scene_small, files, tmp_path, command, capsys):
    """A command line written for `python -m hloc.triangulation` works as it is."""
    sfm_dir = tmp_path / "sfm"
    spelling = {
        "--sfm-dir": "--sfm_dir",
        "--reference-model": "--reference_sfm_model",
        "--image-dir": "--image_dir",
    }
    args = cli_args(synthetic_scene_small, files, sfm_dir)
    hloc_args = [spelling.get(a, a) for a in args] + ["--min_match_score", "0.0"]
    assert "--sfm_dir" in hloc_args and "--sfm-dir" not in hloc_args
    for flags in ([], ["--skip_geometric_verification"], ["--estimate_two_view_geometries"]):
        assert command(*hloc_args, *flags, "--overwrite", "--quiet") == 0, flags
        out = capsys.readouterr().out
        summary = json.loads(out[: out.rindex("}") + 1])
        assert summary["num_reg_images"] == 5 and summary["num_points3D"] > 50
    assert command(*hloc_args, "--overwrite", "--verbose") == 0


def test_cli_summary_and_existing_model(synthetic_scene_small, files, tmp_path, command, capsys):
    sfm_dir = tmp_path / "sfm"
    args = cli_args(synthetic_scene_small, files, sfm_dir)
    assert command(*args, "--quiet") == 0
    out = capsys.readouterr().out
    summary = json.loads(out[: out.rindex("}") + 1])
    assert summary["num_reg_images"] == 5 and summary["num_points3D"] > 50
    assert summary["num_verified_pairs"] > 0
    assert out.rstrip().endswith(f"written to {sfm_dir}")
    before = fingerprint(sfm_dir)
    assert command(*args, "--quiet") == 2
    err = capsys.readouterr().err.strip().splitlines()
    previous = "database.db, cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin"
    assert err == [
        f"xrefine-sfm triangulate-hloc: error: {sfm_dir}: holds a previous model ({previous}); "
        "pass --overwrite to replace it, or choose another --sfm-dir"
    ]
    assert fingerprint(sfm_dir) == before
    assert command(*args, "--quiet", "--overwrite", "--skip-geometric-verification") == 0
    assert fingerprint(sfm_dir).keys() == before.keys()
    assert pycolmap.Reconstruction(sfm_dir).num_points3D() != summary["num_points3D"]  # replaced


def test_cli_errors_are_one_line_and_write_nothing(synthetic_scene_small, files, tmp_path, command, capsys):
    args = cli_args(synthetic_scene_small, files, tmp_path / "sfm")
    missing = tmp_path / "missing.h5"
    assert command(*args, "--matches", missing) == 2
    expected = f"xrefine-sfm triangulate-hloc: error: {missing}: matches file not found"
    assert capsys.readouterr().err.strip() == expected
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert command(*args, "--sfm-dir", a_file) == 2
    assert f"{a_file}: --sfm-dir exists and is not a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_cli_refuses_to_replace_its_features_input(synthetic_scene_small, files, tmp_path, command, capsys):
    sfm_dir = tmp_path / "sfm"
    sfm_dir.mkdir()
    features = sfm_dir / "refined_features.h5"
    features.write_bytes(files.features.read_bytes())
    assert (
        command(
            *cli_args(synthetic_scene_small, files, sfm_dir),
            "--features",
            features,
            "--refine",
            "--overwrite",
        )
        == 2
    )
    assert f"{features}: is the --features input; inputs are never written" in capsys.readouterr().err
    assert features.read_bytes() == files.features.read_bytes()


def test_cli_help_explains_every_option(command, capsys):
    with pytest.raises(SystemExit):
        command("--help")
    text = " ".join(capsys.readouterr().out.split())
    for option, words in [
        ("--sfm-dir", "output folder"),
        ("--reference-model", "known poses"),
        ("--overwrite", "replace a previous model"),
        ("--quiet", "final summary"),
        ("--refine", "XRefine"),
        ("--weights", "weights for --refine"),
        ("--estimate-two-view-geometries", "RANSAC"),
        ("--min-match-score", "matching_scores0"),
    ]:
        assert option in text and words in text, option
