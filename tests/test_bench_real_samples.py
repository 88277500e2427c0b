"""pipelines/bench_real_samples.py's split by the views' in-plane rotation: angles of Jacobians we make."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_training_real_loss import posed_samples

from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.training.init import initialise


@pytest.fixture(scope="module")
def bench(load_pipeline):
    return load_pipeline("bench_real_samples")


def similarity(angle_deg: float, scale: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_in_plane_rotation_is_the_angle_of_the_jacobians_similarity(bench):
    shear = np.array([[1.0, 0.3], [0.0, 1.0]])  # its closest similarity turns by atan(0.3 / 2)
    jacobians = np.stack([similarity(40, 1.3), similarity(-100, 0.7), np.eye(2), similarity(180, 1.0), shear])
    angles = bench.in_plane_rotation_deg(jacobians)
    assert angles[:4] == pytest.approx([40, 100, 0, 180], abs=1e-9)
    assert angles[4] == pytest.approx(np.degrees(np.arctan(0.15)), abs=1e-9)


def test_rotation_rows_split_the_detected_members_by_the_views_rotation(bench):
    samples, _ = posed_samples(["real-detected"] * 30 + ["real-sift"] * 10)
    samples.jacobian = np.stack(
        [similarity(a, 1.0) for a in [5] * 15 + [20] * 10 + [90] * 5 + [0] * 10]
    ).astype(np.float32)
    torch.manual_seed(0)
    rows = bench.rotation_rows(initialise(XRefineNet("small", "second")), samples)
    assert list(rows) == ["0-15", "15-30", "30-180"]
    assert [rows[k]["share"] for k in rows] == pytest.approx([0.5, 1 / 3, 1 / 6])  # of the 30 detected
    assert all(rows[k]["across_after_p90"] >= rows[k]["across_after_median"] >= 0 for k in rows)
