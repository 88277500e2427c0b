"""Training losses against values computed by hand."""

from __future__ import annotations

import math

import pytest
import torch

from xrefine_sfm.training.losses import charbonnier, endpoint_loss, sampson_distance, sampson_loss


def test_endpoint_loss_hand_values():
    pred = torch.tensor([[3.0, 4.0], [1.0, 1.0]])
    target = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    # distances 5 and 0: (sqrt(25 + 0.0625) - 0.25 + 0) / 2
    assert endpoint_loss(pred, target, eps=0.25).item() == pytest.approx(
        (math.sqrt(25.0625) - 0.25) / 2, rel=1e-6
    )
    assert charbonnier(torch.tensor(0.0)).item() == 0.0
    # Far from zero it grows like the distance itself (robust), near zero like d^2 / (2 eps).
    assert charbonnier(torch.tensor(100.0), eps=0.25).item() == pytest.approx(99.75, abs=1e-3)
    assert charbonnier(torch.tensor(0.01), eps=0.25).item() == pytest.approx(0.01**2 / 0.5, rel=1e-2)


def test_endpoint_loss_with_normals_counts_the_component_along_them():
    pred = torch.tensor([[3.0, 4.0], [3.0, 4.0]])
    target = torch.zeros(2, 2)
    normals = torch.tensor([[0.6, -0.8], [0.0, 0.0]])  # first row: |3 * 0.6 - 4 * 0.8| = 1.4; second: all 5
    assert endpoint_loss(pred, target, eps=0.25, normals=normals).item() == pytest.approx(
        (math.sqrt(1.96 + 0.0625) + math.sqrt(25.0625) - 0.5) / 2, rel=1e-6
    )


def sideways_translation():
    """Cameras side by side: R = I, t = (1, 0, 0), so E = [t]x and epipolar lines are image rows."""
    E = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    K = torch.tensor([100.0, 100.0, 50.0, 40.0])  # fx, fy, cx, cy
    return E, K


def test_sampson_distance_for_a_row_offset():
    E, _ = sideways_translation()
    x1 = torch.tensor([[0.1, 0.2, 1.0]])
    x2 = torch.tensor([[0.3, 0.25, 1.0]])
    # x2^T E x1 = y1 - y2 = -0.05; E x1 = (0, -1, y1), E^T x2 = (0, 1, -y2): denominator 0 + 1 + 0 + 1.
    assert sampson_distance(x1, x2, E[None]).item() == pytest.approx(0.05**2 / 2, rel=1e-6)


def test_sampson_loss_threshold_and_blindness_along_the_line():
    E, K = sideways_translation()
    E4, K4 = E.expand(4, 3, 3), K.expand(4, 4)
    p1 = torch.tensor([[20.0, 30.0]] * 4)
    # 1 px off the epipolar row, 0.5 px off, 10 px off (truncated), and 7 px along the row (invisible).
    p2 = torch.tensor([[25.0, 31.0], [25.0, 30.5], [25.0, 40.0], [27.0, 30.0]])
    # d = (dy / f)^2 / 2 and tau = 1.5 / f, so d / tau^2 = dy^2 / (2 * 1.5^2).
    expected = [1 / 4.5, 0.25 / 4.5, 1.0, 0.0]
    per_match = [sampson_loss(p1[i : i + 1], p2[i : i + 1], E4[:1], K4[:1], K4[:1]).item() for i in range(4)]
    assert per_match == pytest.approx(expected, abs=1e-6)
    assert sampson_loss(p1, p2, E4, K4, K4).item() == pytest.approx(sum(expected) / 4, rel=1e-6)


def test_sampson_loss_has_gradients_towards_the_line():
    E, K = sideways_translation()
    p2 = torch.tensor([[25.0, 31.0]], requires_grad=True)
    sampson_loss(torch.tensor([[20.0, 30.0]]), p2, E[None], K[None], K[None]).backward()
    assert p2.grad[0, 0].abs().item() < 1e-9 and p2.grad[0, 1].item() > 0  # moving up (to y=30) lowers it
