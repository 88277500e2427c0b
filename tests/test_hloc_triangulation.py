"""The hloc-style triangulation pipeline on the synthetic ETH3D-layout scene (known poses, exact geometry)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from hloc_files import write_hloc_files
from xrefine_sfm import XRefineError


@pytest.fixture(scope="module")
def pipeline(load_pipeline):
    return load_pipeline("hloc_triangulation")


@pytest.fixture(scope="module")
def files(synthetic_scene_small, tmp_path_factory):
    return write_hloc_files(synthetic_scene_small, tmp_path_factory.mktemp("hloc"))


def run(pipeline, scene, files, sfm_dir, **kwargs):
    return pipeline.main(sfm_dir, scene / "dslr_calibration_undistorted", files.image_dir, files.pairs,
                         files.features, files.matches, **kwargs)


@pytest.mark.parametrize("variant", [{}, {"estimate_two_view_geometries": True}])
def test_triangulates_with_known_poses(pipeline, synthetic_scene_small, files, tmp_path, variant):
    rec = run(pipeline, synthetic_scene_small, files, tmp_path / "sfm", **variant)
    assert rec.num_reg_images() == 5
    assert rec.num_points3D() > 50
    assert 0 < rec.compute_mean_reprojection_error() < 1.5
    assert (tmp_path / "sfm" / "points3D.bin").is_file()


def test_poses_are_the_reference_ones(pipeline, synthetic_scene_small, files, tmp_path):
    import pycolmap
    reference = pycolmap.Reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    rec = run(pipeline, synthetic_scene_small, files, tmp_path / "sfm")
    by_name = {im.name: im for im in reference.images.values()}
    for image in rec.images.values():
        expected = by_name[image.name].cam_from_world().matrix()
        np.testing.assert_allclose(image.cam_from_world().matrix(), expected, atol=1e-9)


def test_refine_then_triangulate(pipeline, synthetic_scene_small, files, small_aos, tmp_path):
    raw = run(pipeline, synthetic_scene_small, files, tmp_path / "raw")
    refined = run(pipeline, synthetic_scene_small, files, tmp_path / "refined", refine=True, model=small_aos)
    assert (tmp_path / "refined" / "refined_features.h5").is_file()
    assert refined.num_points3D() > 50
    assert 0 < refined.compute_mean_reprojection_error() < 1.5
    with h5py.File(files.features) as a, h5py.File(tmp_path / "refined" / "refined_features.h5") as b:
        assert any((a[n]["keypoints"][()] != b[n]["keypoints"][()]).any() for n in files.names)
    assert raw.num_points3D() > 50


def test_pair_outside_the_model(pipeline, synthetic_scene_small, files, tmp_path):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(files.pairs.read_text() + f"{files.names[0]} other/IMG.JPG\n")
    with pytest.raises(XRefineError, match=r"pairs\.txt: the pair .* other/IMG\.JPG names an image that is not"):
        pipeline.main(tmp_path / "sfm", synthetic_scene_small / "dslr_calibration_undistorted", files.image_dir,
                      pairs, files.features, files.matches)
