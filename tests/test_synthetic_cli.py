"""`xrefine-sfm synth`: help, a small run, and clear errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main
from xrefine_sfm.synthetic import generate_scene


def test_help_lists_the_options():
    result = subprocess.run(
        [sys.executable, "-m", "xrefine_sfm", "synth", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0
    for option in ("--output", "--preset", "--images", "--width", "--seed", "--quiet", "indoor", "outdoor"):
        assert option in result.stdout


def test_a_bad_preset_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--output", str(tmp_path / "scene"), "--preset", "moon"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'moon'" in capsys.readouterr().err
    with pytest.raises(XRefineError, match="preset 'moon': unknown scene preset"):
        generate_scene(tmp_path / "scene", preset="moon")
    assert not (tmp_path / "scene").exists()


def test_a_run_writes_a_scene_and_never_overwrites_one_silently(tmp_path, capsys):
    out = tmp_path / "scene"
    args = ["synth", "--output", str(out), "--images", "2", "--width", "96", "--scan-step", "2", "--quiet"]
    assert main(args) == 0
    assert len(list((out / "images" / "dslr_images_undistorted").glob("DSC_*.JPG"))) == 2
    assert (out / "dslr_scan_eval" / "scan_alignment.mlp").is_file()
    capsys.readouterr()
    assert main(args) == 2
    assert "already holds a scene" in capsys.readouterr().err
    assert main(args + ["--images", "3", "--overwrite"]) == 0
    assert len(list((out / "images" / "dslr_images_undistorted").glob("DSC_*.JPG"))) == 3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_images": 1}, "num_images=1"),
        ({"width": 10}, "width=10"),
        ({"scan_step_deg": 0.0}, "scan_step_deg=0.0"),
    ],
)
def test_bad_sizes_are_refused(tmp_path, kwargs, message):
    with pytest.raises(XRefineError, match=message):
        generate_scene(tmp_path / "scene", **kwargs)
