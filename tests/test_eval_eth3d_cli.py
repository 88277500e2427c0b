"""The eval_eth3d command line: output lines, --json, coloured clouds, errors and exit codes, wiring.

The scene is test_eval_eth3d_scenes.two_grid_scene, written to disk byte by byte; its numbers are worked
out by hand there.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_eval_eth3d_scenes import two_grid_scene

from eval_eth3d import read_ply
from eval_eth3d.cli import main

EXPECTED_LINES = [
    "Tolerances: 0.01 0.02",
    "Completenesses: 0.5 0.714286",
    "Accuracies: 0.7 1",
    "F1-scores: 0.583333 0.833333",
]
GREEN, RED, BLUE = [0, 255, 0], [255, 0, 0], [0, 0, 255]
PROG = "python -m eval_eth3d"
OFFICIAL_FLAGS = (
    "--reconstruction_ply_path",
    "--ground_truth_mlp_path",
    "--voxel_size",
    "--beam_start_radius_meters",
    "--beam_divergence_halfangle_deg",
    "--completeness_cloud_output_path",
    "--accuracy_cloud_output_path",
)


def write_scene(folder: Path, matrix_last_row: str = "0 0 0 1") -> tuple[Path, Path]:
    """Scan as a PCL-style binary PLY (float x, y, z), reconstruction as ASCII with colours, and the .mlp."""
    scene = two_grid_scene()
    (folder / "scans").mkdir()
    scan = scene["scan_local"]
    head = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(scan)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    (folder / "scans" / "scan1.ply").write_bytes(
        head.encode() + b"".join(struct.pack("<fff", *p) for p in scan)
    )
    rows = [f"{x!r} {y!r} {z!r} 128 128 128" for x, y, z in scene["reconstruction"].tolist()]
    reconstruction = folder / "reconstruction.ply"
    reconstruction.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n" + "\n".join(rows) + "\n"
    )
    rows_3x4 = scene["global_T_scan"][:3].tolist()
    matrix = "\n".join(" ".join(repr(v) for v in row) for row in rows_3x4) + f"\n{matrix_last_row}\n"
    mlp = folder / "scan_alignment.mlp"
    mlp.write_text(
        f"<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n"
        f'  <MLMesh label="scan1" filename="scans/scan1.ply">\n   <MLMatrix44>\n{matrix}</MLMatrix44>\n'
        f"  </MLMesh>\n </MeshGroup>\n</MeshLabProject>\n"
    )
    return reconstruction, mlp


def scene_args(reconstruction: Path, mlp: Path, *extra: str) -> list[str]:
    return [
        "--reconstruction_ply_path",
        str(reconstruction),
        "--ground_truth_mlp_path",
        str(mlp),
        "--tolerances",
        "0.02,0.01",
        "--voxel_size",
        "0.1",
        "--quiet",
        *extra,
    ]


def test_prints_the_four_official_lines_and_writes_json(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    assert main(scene_args(reconstruction, mlp, "--json", str(tmp_path / "result.json"))) == 0
    assert capsys.readouterr().out.splitlines()[-4:] == EXPECTED_LINES
    record = json.loads((tmp_path / "result.json").read_text())
    assert record["tolerances"] == [0.01, 0.02]
    assert record["accuracies"] == pytest.approx([0.7, 1.0], abs=1e-6)
    assert record["completenesses"] == pytest.approx([0.5, 5 / 7], abs=1e-6)
    assert record["f1_scores"] == pytest.approx([7 / 12, 5 / 6], abs=1e-6)
    assert record["num_reconstruction_points"] == 3 and record["num_ground_truth_points"] == 4
    assert record["num_accurate"] == [2, 3] and record["num_inaccurate"] == [1, 0]
    assert record["num_complete"] == [2, 3] and record["num_completeness_cells"] == 7
    assert record["voxel_size"] == 0.1 and record["ground_truth_mlp_path"] == str(mlp)


def test_gflags_style_equals_and_default_beam_parameters(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    args = [
        f"--reconstruction_ply_path={reconstruction}",
        f"--ground_truth_mlp_path={mlp}",
        "--tolerances=0.01,0.02",
        "--voxel_size=0.1",
        "--beam_start_radius_meters=0.001125",
        "--beam_divergence_halfangle_deg=0.011",
        "--quiet",
    ]
    assert main(args) == 0
    assert capsys.readouterr().out.splitlines()[-4:] == EXPECTED_LINES


def test_dashed_spellings_of_the_official_flags(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    args = [
        "--reconstruction-ply-path",
        str(reconstruction),
        f"--ground-truth-mlp-path={mlp}",
        "--tolerances=0.01,0.02",
        "--voxel-size",
        "0.1",
        "--beam-start-radius-meters=0.001125",
        "--beam-divergence-halfangle-deg=0.011",
        "--accuracy-cloud-output-path",
        str(tmp_path / "acc"),
        "--completeness-cloud-output-path",
        str(tmp_path / "comp"),
        "--quiet",
    ]
    assert main(args) == 0
    assert capsys.readouterr().out.splitlines()[-4:] == EXPECTED_LINES
    assert (tmp_path / "acc.tolerance_0.01.ply").is_file()
    assert (tmp_path / "comp.tolerance_0.02.ply").is_file()


def test_help_lists_each_official_flag_once_and_names_its_alias(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "250")  # argparse wraps at hyphens too
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for flag in OFFICIAL_FLAGS:
        alias = flag.replace("_", "-")
        assert text.count(f"{flag} ") >= 1 and (f"(also {alias})" in text or f"(also {alias};" in text)
        assert text.count(alias) == 1  # only in the note, not as a second spelling in the option list


def test_a_missing_required_flag_names_the_official_spelling(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["--ground-truth-mlp-path", str(tmp_path / "x.mlp")])
    assert info.value.code == 2
    # One spelling, not "--reconstruction_ply_path/--reconstruction-ply-path".
    last = capsys.readouterr().err.strip()
    assert last.endswith("the following arguments are required: --reconstruction_ply_path")


def test_coloured_clouds_per_tolerance(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    accuracy, completeness = tmp_path / "out" / "acc", tmp_path / "out" / "comp"
    accuracy.parent.mkdir()
    assert (
        main(
            scene_args(
                reconstruction,
                mlp,
                "--accuracy_cloud_output_path",
                str(accuracy),
                "--completeness_cloud_output_path",
                str(completeness),
            )
        )
        == 0
    )
    assert sorted(p.name for p in accuracy.parent.iterdir()) == [
        "acc.tolerance_0.01.ply",
        "acc.tolerance_0.02.ply",
        "comp.tolerance_0.01.ply",
        "comp.tolerance_0.02.ply",
    ]
    scene = two_grid_scene()
    cloud = read_ply(f"{accuracy}.tolerance_0.01.ply")
    assert np.allclose(cloud.xyz, scene["reconstruction"], atol=1e-6)
    assert cloud.colour.tolist() == [GREEN, RED, GREEN]
    assert read_ply(f"{accuracy}.tolerance_0.02.ply").colour.tolist() == [GREEN, GREEN, GREEN]
    cloud = read_ply(f"{completeness}.tolerance_0.01.ply")
    assert np.allclose(cloud.xyz, scene["scan_local"] + scene["global_T_scan"][:3, 3], atol=1e-6)
    assert cloud.colour.tolist() == [GREEN, RED, GREEN, RED]
    assert read_ply(f"{completeness}.tolerance_0.02.ply").colour.tolist() == [GREEN, GREEN, GREEN, RED]


def test_unobserved_points_are_blue_in_the_accuracy_cloud(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    reconstruction.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n9 9 9\n"
    )
    assert main(scene_args(reconstruction, mlp, "--accuracy_cloud_output_path", str(tmp_path / "a"))) == 0
    assert read_ply(tmp_path / "a.tolerance_0.01.ply").colour.tolist() == [BLUE]
    assert capsys.readouterr().out.splitlines()[-2] == "Accuracies: 0 0"


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    return err[0]


def test_missing_reconstruction_exits_2(tmp_path, capsys):
    _, mlp = write_scene(tmp_path)
    assert main(scene_args(tmp_path / "missing.ply", mlp)) == 2
    assert one_error_line(capsys) == f"{PROG}: error: {tmp_path / 'missing.ply'}: no such file"


def test_reconstruction_without_xyz_exits_2(tmp_path, capsys):
    _, mlp = write_scene(tmp_path)
    bad = tmp_path / "uv.ply"
    bad.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nproperty float v\nend_header\n1 2\n"
    )
    assert main(scene_args(bad, mlp)) == 2
    assert one_error_line(capsys) == f"{PROG}: error: {bad}: the PLY vertex element has no x/y/z property"


def test_bad_last_matrix_row_exits_1(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path, matrix_last_row="0 0 0 2")
    assert main(scene_args(reconstruction, mlp)) == 1
    line = one_error_line(capsys)
    assert line.startswith(f"{PROG}: error: {mlp}: ") and "last row '0 0 0 2', expected '0 0 0 1'" in line


def test_missing_scan_and_missing_mlp_exit_1(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    (tmp_path / "scans" / "scan1.ply").unlink()
    assert main(scene_args(reconstruction, mlp)) == 1
    assert one_error_line(capsys) == f"{PROG}: error: {tmp_path / 'scans' / 'scan1.ply'}: no such file"
    assert main(scene_args(reconstruction, tmp_path / "none.mlp")) == 1
    assert one_error_line(capsys) == f"{PROG}: error: {tmp_path / 'none.mlp'}: no such file"


def test_bad_tolerance_list_is_a_usage_error(tmp_path, capsys):
    reconstruction, mlp = write_scene(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(
            [
                "--reconstruction_ply_path",
                str(reconstruction),
                "--ground_truth_mlp_path",
                str(mlp),
                "--tolerances",
                "0.01,two",
            ]
        )
    assert info.value.code == 2
    assert "not a comma-separated list of numbers: '0.01,two'" in capsys.readouterr().err


def test_xrefine_sfm_subcommand_runs_the_same_evaluation(tmp_path, capsys):
    from xrefine_sfm.cli import main as xrefine_main

    reconstruction, mlp = write_scene(tmp_path)
    assert xrefine_main(["eval-eth3d", *scene_args(reconstruction, mlp)]) == 0
    assert capsys.readouterr().out.splitlines()[-4:] == EXPECTED_LINES


def test_xrefine_sfm_subcommand_errors_are_its_own_one_line_exit_2(tmp_path):
    """Through `xrefine-sfm`, in its own process: a failure the standalone program exits 1 for, and an
    unreadable reconstruction (2), both read `xrefine-sfm eval-eth3d: error: ...` and exit 2."""
    reconstruction, mlp = write_scene(tmp_path)
    for ply, where, missing in (
        (reconstruction, tmp_path / "none.mlp", tmp_path / "none.mlp"),
        (tmp_path / "none.ply", mlp, tmp_path / "none.ply"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "xrefine_sfm", "eval-eth3d", *scene_args(ply, where)],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parents[1],
            timeout=120,
        )
        expected = f"xrefine-sfm eval-eth3d: error: {missing}: no such file\n"
        assert (done.returncode, done.stderr) == (2, expected)


def test_python_dash_m_without_xrefine_sfm(tmp_path):
    """`python -m eval_eth3d` works, and eval_eth3d never imports xrefine_sfm."""
    reconstruction, mlp = write_scene(tmp_path)
    code = (
        "import runpy, sys; sys.argv = ['eval_eth3d'] + sys.argv[1:]\n"
        "try:\n    runpy.run_module('eval_eth3d', run_name='__main__')\n"
        "finally:\n    assert 'xrefine_sfm' not in sys.modules, 'eval_eth3d imported xrefine_sfm'\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *scene_args(reconstruction, mlp)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[1],
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-4:] == EXPECTED_LINES
    done = subprocess.run(
        [sys.executable, "-c", code, *scene_args(tmp_path / "none.ply", mlp)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parents[1],
        timeout=120,
    )
    assert (done.returncode, done.stderr) == (2, f"{PROG}: error: {tmp_path / 'none.ply'}: no such file\n")
