"""No command ever writes over its own inputs (issue 36): every output, ``--overwrite`` or not, is checked
against every input (through symlinks) by one rule, ``eval_eth3d.outputs.check_outputs``, before any work.

Real files throughout: the three-view scene of test_triangulate (a text model and a database of exact
projections), the rendered planar grid scene, the hand-made ETH3D scene of test_eval_eth3d_cli."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest
from test_eval_eth3d_cli import scene_args, write_scene
from test_triangulate import three_view_scene

from eval_eth3d.outputs import check_outputs
from hloc_files import write_hloc_arrays
from xrefine_sfm.cli import main


def fingerprint(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` with the sha256 of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def refused(capsys, argv: list[str]) -> str:
    """Run ``xrefine-sfm argv`` in this process; expect exit 2 and one error line, return its message."""
    capsys.readouterr()
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    prefix = f"xrefine-sfm {argv[0]}: error: "
    assert err[0].startswith(prefix), err
    return err[0][len(prefix) :]


def triangulate_argv(model_dir: Path, database: Path, image_dir: Path, output: Path, *extra) -> list:
    return [
        "triangulate",
        "--reference-model",
        model_dir,
        "--database",
        database,
        "--image-path",
        image_dir,
        "--output",
        output,
        "--verification",
        "none",
        "--quiet",
        *extra,
    ]


def test_triangulate_never_replaces_its_database(capsys, tmp_path):
    """Item 1: `--output w --overwrite` with the input at w/database.db replaced it with its own database."""
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    work = tmp_path / "w"
    work.mkdir()
    mine = work / "database.db"
    shutil.copyfile(database, mine)
    before = fingerprint(tmp_path)
    message = refused(capsys, triangulate_argv(model_dir, mine, image_dir, work, "--overwrite"))
    assert message.startswith(f"{mine}: is the --database input; inputs are never written")
    assert fingerprint(tmp_path) == before


def test_no_output_lands_in_the_reference_model(capsys, tmp_path, read_db):
    """Item 4: --output / --sfm-dir equal to the reference model replaced its .bin files (--overwrite), or,
    for a text model, added .bin files that pycolmap then read as the model (even without --overwrite)."""
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    binary = tmp_path / "binary"
    binary.mkdir()
    pycolmap.Reconstruction(model_dir).write(binary)
    dump = read_db(database)
    names = dump.images
    hloc = write_hloc_arrays(
        tmp_path / "hloc",
        image_dir,
        {names[i]: dump.keypoints[i] for i in names},
        {(names[1], names[2]): np.c_[np.arange(200), np.arange(200)]},
    )
    before = fingerprint(tmp_path)
    message = refused(capsys, triangulate_argv(binary, database, image_dir, binary, "--overwrite"))
    assert message.startswith(f"{binary / 'cameras.bin'}: is a file of the --reference-model folder {binary}")
    for model, extra in ((model_dir, []), (binary, ["--overwrite"])):
        message = refused(
            capsys,
            [
                "triangulate-hloc",
                "--sfm-dir",
                model,
                "--reference-model",
                model,
                "--image-dir",
                image_dir,
                "--pairs",
                hloc.pairs,
                "--features",
                hloc.features,
                "--matches",
                hloc.matches,
                "--skip-geometric-verification",
                "--quiet",
                *extra,
            ],
        )
        assert message.startswith(f"{model / 'database.db'}: lies in the --reference-model folder {model}")
    assert fingerprint(tmp_path) == before


def test_eval_json_never_replaces_an_input(capsys, tmp_path):
    """Item 2: --json wrote over any file, the reconstruction and the ground truth included."""
    reconstruction, mlp = write_scene(tmp_path)
    link = tmp_path / "link.json"
    link.symlink_to(reconstruction)
    before = fingerprint(tmp_path)
    for target, source in (
        (reconstruction, "--reconstruction_ply_path"),
        (mlp, "--ground_truth_mlp_path"),
        (tmp_path / "scans" / "scan1.ply", "--ground_truth_mlp_path"),
        (link, "--reconstruction_ply_path"),
    ):
        message = refused(
            capsys, ["eval-eth3d", *scene_args(reconstruction, mlp, "--json", target, "--overwrite")]
        )
        assert message.startswith(f"{target}: is the {source} input"), message
    assert fingerprint(tmp_path) == before
    result = tmp_path / "result.json"
    result.write_text("an earlier result")
    message = refused(capsys, ["eval-eth3d", *scene_args(reconstruction, mlp, "--json", result)])
    assert message == f"{result}: already exists; pass --overwrite to replace it, or choose another name"
    assert result.read_text() == "an earlier result"
    assert main(["eval-eth3d", *scene_args(reconstruction, mlp, "--json", str(result), "--overwrite")]) == 0
    assert '"accuracies"' in result.read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_refine_report_never_replaces_a_photo(capsys, grid_db):
    """Item 3: `refine --report images/X --overwrite` replaced the photo with JSON."""
    photo = grid_db.image_dir / grid_db.names[1]
    before = fingerprint(grid_db.image_dir), grid_db.database.read_bytes()
    message = refused(
        capsys,
        [
            "refine",
            "--database",
            grid_db.database,
            "--image-path",
            grid_db.image_dir,
            "--report",
            photo,
            "--overwrite",
            "--threads",
            "1",
            "--quiet",
        ],
    )
    assert (
        message
        == f"{photo}: is a file of the --image-path folder {grid_db.image_dir}; inputs are never written"
    )
    assert (fingerprint(grid_db.image_dir), grid_db.database.read_bytes()) == before


@pytest.mark.parametrize("flag", ["--report", "--output"])
def test_refine_hloc_never_replaces_its_pairs_file(capsys, grid_scene, tmp_path, read_db, flag):
    """Item 3: `refine-hloc --report pairs.txt --overwrite` turned the pairs file into JSON."""
    dump = read_db(grid_scene.database)
    names = dump.images
    matches = {}
    for pair_id, m in dump.matches.items():
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        matches[(names[i], names[j])] = m[np.unique(m[:, 0], return_index=True)[1]]
    hloc = write_hloc_arrays(
        tmp_path / "hloc", grid_scene.image_dir, {names[i]: dump.keypoints[i] for i in names}, matches
    )
    output = tmp_path / "refined.h5"
    argv = [
        "refine-hloc",
        "--features",
        hloc.features,
        "--matches",
        hloc.matches,
        "--pairs",
        hloc.pairs,
        "--image-path",
        grid_scene.image_dir,
        "--output",
        output,
        "--overwrite",
        "--threads",
        "1",
        "--quiet",
    ]
    if flag == "--output":
        argv[argv.index("--output") + 1] = hloc.pairs
    else:
        argv += ["--report", hloc.pairs]
    before = fingerprint(tmp_path / "hloc")
    message = refused(capsys, argv)
    assert message.startswith(f"{hloc.pairs}: is the --pairs input; inputs are never written")
    assert fingerprint(tmp_path / "hloc") == before and not output.exists()


def test_two_outputs_of_one_run_are_refused(capsys, grid_db, tmp_path):
    out = tmp_path / "out.db"
    message = refused(
        capsys,
        ["refine", "--database", grid_db.database, "--image-path", grid_db.image_dir]
        + ["--output", out, "--report", out, "--quiet"],
    )
    assert message == f"{out}: is both --output and --report; give each output its own name"
    assert not out.exists()


def test_the_rule_follows_symlinks_and_hard_links(tmp_path):
    """The rule itself: a link to an input, a hard link, `..`, and new files in a sealed folder."""
    source = tmp_path / "in" / "data.bin"
    source.parent.mkdir()
    source.write_bytes(b"input")
    (tmp_path / "soft").symlink_to(source)
    (tmp_path / "hard").hardlink_to(source)
    (tmp_path / "model").mkdir()
    for output in (tmp_path / "soft", tmp_path / "hard", tmp_path / "in" / ".." / "in" / "data.bin"):
        with pytest.raises(ValueError, match=r"is the --in input; inputs are never written"):
            check_outputs([("--out", output)], [("--in", source)], overwrite=True, error=ValueError)
    with pytest.raises(ValueError, match=r"lies in the --model folder"):
        check_outputs(
            [("--out", tmp_path / "model" / "new.bin")],
            sealed=[("--model", tmp_path / "model")],
            error=ValueError,
        )
    check_outputs([("--out", tmp_path / "in" / "new.bin")], [("--in", source.parent)], error=ValueError)
    assert source.read_bytes() == b"input"
