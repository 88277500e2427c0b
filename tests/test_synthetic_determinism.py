"""A seed fixes a scene: the same seed gives byte-identical files, another seed another geometry."""

from __future__ import annotations

from pathlib import Path

import pytest

from xrefine_sfm.synthetic import generate_scene

pytestmark = pytest.mark.renders  # every test here renders or loads a rendered scene


def _tiny(folder: Path, preset: str, seed: int) -> dict[str, bytes]:
    generate_scene(folder, preset=preset, num_images=2, width=120, seed=seed, quiet=True, scan_step_deg=1.0)
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("preset", ["indoor", "outdoor"])
def test_the_same_seed_gives_identical_files(tmp_path, preset):
    first, second = _tiny(tmp_path / "a", preset, 3), _tiny(tmp_path / "b", preset, 3)
    assert list(first) == list(second)
    assert [name for name in first if first[name] != second[name]] == []
    assert sum(name.endswith(".JPG") for name in first) == 2


def test_another_seed_gives_another_scene(tmp_path):
    first, second = _tiny(tmp_path / "a", "indoor", 3), _tiny(tmp_path / "b", "indoor", 4)
    assert first["ground_truth/mesh.ply"] != second["ground_truth/mesh.ply"]
    assert (
        first["dslr_calibration_undistorted/images.txt"] != second["dslr_calibration_undistorted/images.txt"]
    )
    jpgs = [name for name in first if name.endswith(".JPG")]
    assert all(first[name] != second.get(name) for name in jpgs)
