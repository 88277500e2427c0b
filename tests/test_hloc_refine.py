"""refine-hloc: only tracked keypoints move, everything else in the file is kept, the result equals refining
the imported and RANSAC-verified database directly, wrong matches stay out of the tracks, hloc's scales
reach the scale check, float16 keypoints come back as float32, keypoints past the border are left alone,
the output has a plain file's permissions, the report speaks of hloc's files, and errors name the user's
files."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from hloc_files import write_hloc_files
from xrefine_sfm import XRefineError, logger
from xrefine_sfm.cli import build_parser
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.refinement.engine import refine_database
from xrefine_sfm.refinement.hloc import HLOC_MAX_SHIFT, build_database, refine_hloc_features
from xrefine_sfm.refinement.tracks import MODEL_STRATEGIES
from xrefine_sfm.sfm.triangulation import verify_ransac


@pytest.fixture(scope="module")
def files(synthetic_scene_small, tmp_path_factory):
    return write_hloc_files(synthetic_scene_small, tmp_path_factory.mktemp("hloc"))


@pytest.fixture(scope="module")
def refined(files, default_model, tmp_path_factory):
    digests = {
        p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (files.features, files.matches, files.pairs)
    }
    output = tmp_path_factory.mktemp("out") / "refined_features.h5"
    report = refine_hloc_features(
        files.features, files.matches, files.pairs, files.image_dir, output, model=default_model, quiet=True
    )
    return output, report, digests


def refine(files, output, model, **options):
    """``refine_hloc_features`` of the test files into ``output``, quietly."""
    return refine_hloc_features(
        files.features,
        files.matches,
        files.pairs,
        files.image_dir,
        output,
        model=model,
        quiet=True,
        **options,
    )


def hloc_argv(files, output) -> list[str]:
    """``xrefine-sfm refine-hloc`` with the test files as inputs and ``output``."""
    inputs = ["--features", files.features, "--matches", files.matches, "--pairs", files.pairs]
    return ["refine-hloc", *map(str, inputs), "--image-path", str(files.image_dir), "--output", str(output)]


def h5_items(path):
    """name -> (dtype, shape, bytes, attrs) of every dataset; group name -> attrs of every group."""
    items = {}
    with h5py.File(path) as f:

        def visit(name, obj):
            attrs = {k: np.asarray(v).tobytes() for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                items[name] = (obj.dtype, obj.shape, obj[()].tobytes(), attrs)
            else:
                items[name] = attrs

        f.visititems(visit)
    return items


def matched_keypoints(files):
    """name -> bool [N]: keypoints with a match in any pair, from matches0 of both orders."""
    with h5py.File(files.features) as f:
        used = {n: np.zeros(len(f[n]["keypoints"]), bool) for n in files.names}
    with h5py.File(files.matches) as m:
        for a in files.names:
            for b in files.names:
                key = a.replace("/", "-") + "/" + b.replace("/", "-")
                if key in m:
                    matches0 = m[key]["matches0"][()]
                    used[a][matches0 >= 0] = True
                    used[b][matches0[matches0 >= 0]] = True
    return used


def test_inputs_unchanged(refined):
    _, _, digests = refined
    for path, digest in digests.items():
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, path


def test_only_tracked_keypoints_move(files, refined):
    output, report, _ = refined
    before, after = h5_items(files.features), h5_items(output)
    assert before.keys() == after.keys()
    used = matched_keypoints(files)
    moved = 0
    for name, item in before.items():
        if not name.endswith("/keypoints"):
            assert after[name] == item, name  # every other dataset and every attribute, byte for byte
            continue
        dtype, shape, data, attrs = item
        assert after[name][:2] == (dtype, shape) and after[name][3] == attrs
        old = np.frombuffer(data, dtype).reshape(shape)
        new = np.frombuffer(after[name][2], dtype).reshape(shape)
        changed = (old != new).any(axis=1)
        image = name[: -len("/keypoints")]
        assert not changed[~used[image]].any(), image
        assert np.hypot(*(new - old).T).max() < 4.0
        moved += int(changed.sum())
    assert moved == report.keypoints_refined > 100


def test_same_as_refining_the_database(files, refined, default_model, tmp_path):
    output, _, _ = refined
    direct = refine_directly(files, files.features, default_model, tmp_path)
    with h5py.File(output) as f:
        for name in files.names:
            np.testing.assert_array_equal(f[name]["keypoints"][()] + np.float32(0.5), direct[name])


def test_cli(files, default_weights, tmp_path, capsys):
    output = tmp_path / "cli.h5"
    code = cli_main(
        [
            *hloc_argv(files, str(output)),
            "--weights",
            str(default_weights),
            "--quiet",
            "--max-edge",
            "0",
        ]
    )
    assert code == 0 and output.is_file()
    assert "refined" in capsys.readouterr().out


def test_cli_error_names_the_file(files, tmp_path, capsys):
    code = cli_main(
        [
            "refine-hloc",
            "--features",
            str(tmp_path / "missing.h5"),
            "--matches",
            str(files.matches),
            "--pairs",
            str(files.pairs),
            "--image-path",
            str(files.image_dir),
            "--output",
            str(tmp_path / "o.h5"),
        ]
    )
    assert code == 2
    assert "missing.h5: features file not found" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()


def refine_directly(files, features, model, tmp_path, verified: bool = True) -> dict[str, np.ndarray]:
    """name -> float32 COLMAP keypoints of the engine refining the imported database itself, along the
    matches that COLMAP's RANSAC (pycolmap.verify_matches) keeps, or all of them."""
    database = tmp_path / "direct.db"
    id_by_name = build_database(features, files.matches, files.pairs, files.image_dir, database)
    if verified:
        verify_ransac(database, tmp_path)
    refine_database(
        database,
        files.image_dir,
        tmp_path / "direct_refined.db",
        model=model,
        matches="verified" if verified else "raw",
        max_shift=HLOC_MAX_SHIFT,  # refine-hloc's default
        quiet=True,
    )
    shutil.copyfile(tmp_path / "direct_refined.db", tmp_path / "direct_copy.db")
    with pycolmap.Database.open(tmp_path / "direct_copy.db") as db:
        return {name: db.read_keypoints(i)[:, :2] for name, i in id_by_name.items()}


def edited_features(files, tmp_path, edit) -> Path:
    """A copy of the features file whose keypoints of each image are replaced by ``edit(name, keypoints)``."""
    features = tmp_path / "features.h5"
    shutil.copyfile(files.features, features)
    with h5py.File(features, "r+") as f:
        for name in files.names:
            f[name]["keypoints"][...] = edit(name, f[name]["keypoints"][()])
    return features


def test_half_precision_keypoints_are_written_as_float32(
    synthetic_scene_small, default_model, tmp_path, caplog
):
    half = write_hloc_files(synthetic_scene_small, tmp_path / "half", as_half=True)
    output = tmp_path / "refined.h5"
    logger.setLevel("INFO")  # the package's default; an earlier --quiet CLI run in this process raised it
    report = refine_hloc_features(
        half.features, half.matches, half.pairs, half.image_dir, output, model=default_model, quiet=True
    )
    direct = refine_directly(half, half.features, default_model, tmp_path)
    before, after = h5_items(half.features), h5_items(output)
    changed = 0
    with h5py.File(half.features) as a, h5py.File(output) as b:
        for name in half.names:
            old, new = a[name]["keypoints"][()], b[name]["keypoints"][()]
            assert old.dtype == np.float16 and new.dtype == np.float32
            np.testing.assert_array_equal(
                new, direct[name] - np.float32(0.5)
            )  # the engine's values, unrounded
            changed += int((new != old).any(axis=1).sum())
            assert after[f"{name}/keypoints"][3] == before[f"{name}/keypoints"][3]  # attributes kept
            assert (
                after[f"{name}/descriptors"] == before[f"{name}/descriptors"]
            )  # other datasets stay float16
    assert report.keypoints_refined == changed > 100
    assert report.keypoints_refined + report.keypoints_unchanged == report.keypoints_total
    assert (
        f"{changed} refined keypoints written (as float32 in the 5 images whose keypoints were float16)"
        in caplog.text
    )


def test_keypoints_past_the_border_are_left_unrefined(files, default_model, tmp_path):
    used = matched_keypoints(files)
    name = files.names[0]
    with h5py.File(files.features) as f:
        width, height = f[name]["image_size"][()]
    picked = np.flatnonzero(used[name])[:2]

    def past_the_border(
        image, kps
    ):  # as hloc's SIFT: once imported, 0.5 px below the image, 0.25 px left of it
        if image == name:
            kps[picked[0], 1] = height
            kps[picked[1], 0] = -0.75
        return kps

    features = edited_features(files, tmp_path, past_the_border)
    output = tmp_path / "refined.h5"
    # unverified: RANSAC would drop the moved keypoints' matches
    report = refine(
        replace(files, features=features), output, default_model, skip_geometric_verification=True
    )
    assert report.keypoints_outside == 2 and report.keypoints_refined > 100
    assert "2 matched keypoints outside their image left unrefined" in report.summary()
    with h5py.File(features) as a, h5py.File(output) as b:
        np.testing.assert_array_equal(b[name]["keypoints"][()][picked], a[name]["keypoints"][()][picked])
    direct = refine_directly(files, features, default_model, tmp_path, verified=False)  # the engine agrees
    with h5py.File(output) as b:
        for image in files.names:
            np.testing.assert_array_equal(b[image]["keypoints"][()] + np.float32(0.5), direct[image])


def test_errors_name_the_features_file_not_a_temporary_one(files, default_model, tmp_path):
    def not_a_number(image, kps):
        if image == files.names[1]:
            kps[3] = (np.nan, 10.0)
        return kps

    features = edited_features(files, tmp_path, not_a_number)
    with pytest.raises(XRefineError) as err:
        refine_hloc_features(
            features,
            files.matches,
            files.pairs,
            files.image_dir,
            tmp_path / "out.h5",
            model=default_model,
            quiet=True,
        )
    message = str(err.value)
    assert message.startswith(f"{features}: keypoint 3 of image {files.names[1]!r} is not a finite number")
    assert ".refine_hloc" not in message and "hloc.db" not in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5"]  # no output, no temporary folder


def test_reference_choices_need_no_reconstruction(files, tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["refine-hloc", "--help"])
    help_text = capsys.readouterr().out
    assert "--tracks-from" not in help_text and "degree" in help_text
    assert not any(strategy in help_text for strategy in MODEL_STRATEGIES)
    with pytest.raises(SystemExit) as exit_code:
        cli_main(
            [
                *hloc_argv(files, str(tmp_path / "o.h5")),
                "--reference",
                "lowest-error",
            ]
        )
    assert exit_code.value.code == 2
    assert "invalid choice: 'lowest-error'" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()


@pytest.mark.parametrize(
    "case", ["existing output", "output folder", "report folder missing", "existing report"]
)
def test_outputs_are_refused_before_any_work(files, tmp_path, capsys, monkeypatch, case):
    """Like refine's: nothing is overwritten unasked, and a bad --report fails before the run, not after it."""
    output, report = tmp_path / "refined.h5", tmp_path / "report.json"
    if case == "existing output":
        output.write_text("keep me")
    elif case == "output folder":
        output.mkdir()
    elif case == "report folder missing":
        report = tmp_path / "no" / "report.json"
    else:
        report.write_text("keep me")
    monkeypatch.setattr(
        "xrefine_sfm.refinement.hloc.build_database", lambda *a, **k: pytest.fail("work started")
    )
    code = cli_main(
        [
            *hloc_argv(files, str(output)),
            "--report",
            str(report),
            "--quiet",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xrefine-sfm refine-hloc: error: ")
    if case == "existing output":
        assert output.read_text() == "keep me" and "--overwrite" in err[0]
    if case == "existing report":
        assert report.read_text() == "keep me" and "--overwrite" in err[0]


def with_wrong_matches(files, tmp_path, count: int = 40) -> tuple[Path, str, str]:
    """A copy of the matches file whose first pair also matches ``count`` keypoints that no pair matches, at
    random (what NN-ratio matching lets through on repeated texture): wrong matches, each a track of its own
    unless verification drops it."""
    name0, name1 = files.names[:2]
    matches = tmp_path / "matches.h5"
    shutil.copyfile(files.matches, matches)
    used = matched_keypoints(files)
    rng = np.random.default_rng(0)
    free0 = rng.choice(np.flatnonzero(~used[name0]), count, replace=False)
    free1 = rng.choice(np.flatnonzero(~used[name1]), count, replace=False)
    with h5py.File(matches, "r+") as m:
        key = name0.replace("/", "-") + "/" + name1.replace("/", "-")
        matches0 = m[key]["matches0"][()]
        matches0[free0] = free1
        m[key]["matches0"][...] = matches0
    return matches, name0, name1


def test_wrong_matches_stay_out_of_the_tracks(files, default_model, tmp_path):
    """refine-hloc verifies each pair (RANSAC) before building tracks, as the database path's matches are:
    random matches of unmatched keypoints join no track and none of their keypoints moves; with
    ``skip_geometric_verification`` (all tentative matches) they are tracks."""
    clean = refine(files, tmp_path / "clean.h5", default_model)
    matches, name0, _ = with_wrong_matches(files, tmp_path)
    wrong = replace(files, matches=matches)
    runs = {
        skip: refine(wrong, tmp_path / f"skip{skip}.h5", default_model, skip_geometric_verification=skip)
        for skip in (False, True)
    }
    assert runs[False].keypoints_in_tracks - clean.keypoints_in_tracks <= 4  # at most 2 lucky ones
    assert runs[True].keypoints_in_tracks - clean.keypoints_in_tracks >= 60
    assert runs[True].options["skip_geometric_verification"] is True
    with h5py.File(files.features) as a, h5py.File(tmp_path / "skipFalse.h5") as b:
        unmatched = ~matched_keypoints(files)[name0]
        moved = (a[name0]["keypoints"][()] != b[name0]["keypoints"][()]).any(axis=1)
        assert (moved & unmatched).sum() <= 2


def test_scales_and_orientations_reach_the_database(files, tmp_path):
    """hloc's SIFT stores scales and orientations (degrees): they become COLMAP's 4 keypoint columns, so that
    refine's scale check (--max-scale-change) applies to hloc's keypoints as to a database's."""
    database = tmp_path / "hloc.db"
    id_by_name = build_database(files.features, files.matches, files.pairs, files.image_dir, database)
    with pycolmap.Database.open(database) as db, h5py.File(files.features) as f:
        for name, image_id in id_by_name.items():
            keypoints = db.read_keypoints(image_id)
            assert keypoints.shape[1] == 4
            np.testing.assert_allclose(keypoints[:, 2], f[name]["scales"][()], rtol=1e-6)
            np.testing.assert_allclose(keypoints[:, 3], np.deg2rad(f[name]["oris"][()]), rtol=1e-5, atol=1e-6)


def test_output_has_the_permissions_of_a_plain_write(files, default_model, tmp_path):
    """Not mkstemp's 0600: 0666 less the umask, as any other new file (the input is 0644 here)."""
    old = os.umask(0o022)
    try:
        refine(files, tmp_path / "refined.h5", default_model)
        os.umask(0o002)
        refine(files, tmp_path / "shared.h5", default_model)
    finally:
        os.umask(old)
    assert (tmp_path / "refined.h5").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "shared.h5").stat().st_mode & 0o777 == 0o664


def test_report_and_progress_speak_of_hloc_files(files, default_weights, tmp_path, capfd):
    """The report calls features.h5 "features" (not "database"), names matches and pairs, and lists only the
    options that apply to hloc's files; one progress bar, labelled with the features file."""
    report = tmp_path / "report.json"
    code = cli_main(
        [
            *hloc_argv(files, str(tmp_path / "o.h5")),
            "--weights",
            str(default_weights),
            "--report",
            str(report),
        ]
    )
    assert code == 0
    record = json.loads(report.read_text())
    assert record["features"] == str(files.features) and "database" not in record
    assert record["matches"] == str(files.matches) and record["pairs"] == str(files.pairs)
    for database_only in ("backup", "refine_again", "tracks_from", "matches", "dry_run"):
        assert database_only not in record["options"], database_only
    assert "backup" not in record and "previous_runs" not in record
    assert record["options"]["skip_geometric_verification"] is False
    err = capfd.readouterr().err
    bars = {line.split(":")[0] for line in err.replace("\r", "\n").splitlines() if "run/s" in line}
    assert bars == {f"refining {files.features.name}"}
    assert err.count("0/2 [") >= 1 and "refine:" not in err


def test_help_example_has_no_stray_spaces(capsys):
    for command in ("refine-hloc", "triangulate-hloc"):
        with pytest.raises(SystemExit):
            cli_main([command, "--help"])
        text = capsys.readouterr().out
        example = next(p for p in text.split("\n\n") if p.lstrip().startswith(f"xrefine-sfm {command} --"))
        assert "  --" not in example.replace("\n        --", "\n"), example
        assert example.count(" \\\n        --") == 1, example


def test_moves_are_capped_at_one_pixel_by_default(files, refined):
    """hloc's keypoints are detected, so a move beyond 1 px is the network aligning other structure; those
    cost registrations in SfM from scratch (pipelines/bench_hloc_sfm.py). The images are below the working
    resolution, so working pixels are pixels here."""
    output, report, _ = refined
    assert report.options["max_shift"] == HLOC_MAX_SHIFT == 1.0
    with h5py.File(files.features) as a, h5py.File(output) as b:
        shifts = np.concatenate(
            [
                np.hypot(*(b[n]["keypoints"][()] - a[n]["keypoints"][()].astype(np.float32)).T)
                for n in files.names
            ]
        )
    assert 0.5 < shifts.max() <= HLOC_MAX_SHIFT + 1e-3


@pytest.mark.parametrize(("argv", "max_shift"), [([], HLOC_MAX_SHIFT), (["--max-shift", "none"], None)])
def test_the_cap_can_be_lifted_on_the_command_line(tmp_path, argv, max_shift):
    """refine-hloc caps the moves at 1 px by default; `--max-shift none` lifts the cap (refine's default), for
    known-pose triangulation where no registration is at stake."""
    base = "refine-hloc --features f.h5 --matches m.h5 --pairs p.txt --image-path i --output o.h5".split()
    args = build_parser("refine-hloc").parse_args(base + argv)
    assert args.max_shift == max_shift
    with pytest.raises(SystemExit):
        build_parser("refine-hloc").parse_args(base + ["--max-shift", "big"])
