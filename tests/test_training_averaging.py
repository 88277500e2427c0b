"""Weight averaging (`xrefine-sfm average-weights`, `training.averaging`): the weighted mean of every tensor,
its provenance, and refusals that leave files untouched."""

from __future__ import annotations

import hashlib
import json

import cv2  # noqa: F401  (before pycolmap, always)
import pytest
import torch

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.weights import load_weights, save_weights
from xrefine_sfm.training import averaging


def random_weights(folder, name, seed, head="second"):
    torch.manual_seed(seed)
    return save_weights(XRefineNet("small", head), folder / name)


def test_average_is_the_weighted_mean_and_names_its_parents(tmp_path):
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    out = averaging.main([a, b], tmp_path / "soup.pt", fractions=[0.25, 0.75])
    state_a, state_b = (torch.load(p, weights_only=True) for p in (a, b))
    averaged = load_weights(out).state_dict()
    assert set(averaged) == set(state_a)
    for key, value in averaged.items():
        assert torch.allclose(value, 0.25 * state_a[key] + 0.75 * state_b[key], rtol=0, atol=1e-7), key
    assert not torch.equal(averaged["encoder.conv1a.weight"], state_a["encoder.conv1a.weight"])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["head"] == "second" and meta["variant"] == "small"
    assert meta["provenance"]["parents"] == [
        {"weights": str(p), "sha256": hashlib.sha256(p.read_bytes()).hexdigest(), "fraction": f}
        for p, f in ((a, 0.25), (b, 0.75))
    ]


def test_average_of_a_network_with_itself_is_that_network(tmp_path):
    a = random_weights(tmp_path, "a", 3)
    out = averaging.main([a, a, a], tmp_path / "same.pt")
    original = torch.load(a, weights_only=True)
    averaged = torch.load(out, weights_only=True)
    # thirds of one tensor sum back to it within one rounding step
    assert all(torch.allclose(averaged[k], original[k], rtol=1e-6, atol=1e-8) for k in original)
    assert [
        p["fraction"] for p in json.loads(out.with_suffix(".json").read_text())["provenance"]["parents"]
    ] == [pytest.approx(1 / 3)] * 3


def test_refusals_name_the_problem_and_write_nothing(tmp_path):
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    two_view = random_weights(tmp_path, "tv", 4, head="two-view")
    out = tmp_path / "out.pt"
    with pytest.raises(XRefineError, match="at least two weights files, got 1"):
        averaging.main([a], out)
    with pytest.raises(XRefineError, match="1 fractions for 2 weights files"):
        averaging.main([a, b], out, fractions=[1.0])
    with pytest.raises(XRefineError, match=r"must be positive and sum to 1"):
        averaging.main([a, b], out, fractions=[0.7, 0.7])
    with pytest.raises(XRefineError, match=r"must be positive and sum to 1"):
        averaging.main([a, b], out, fractions=[1.5, -0.5])
    with pytest.raises(XRefineError, match=rf"{two_view}: a small two-view network cannot be averaged"):
        averaging.main([a, two_view], out)
    with pytest.raises(XRefineError, match=rf"{b}: is the WEIGHTS input"):
        averaging.main([a, b], b)
    assert not out.exists() and not out.with_suffix(".json").exists()
    before = b.read_bytes()
    out.write_bytes(b"keep me")
    with pytest.raises(XRefineError, match=rf"{out}: already exists"):
        averaging.main([a, b], out)
    assert out.read_bytes() == b"keep me" and b.read_bytes() == before


def test_official_weights_cannot_be_averaged_into_ours(official_weights, tmp_path):
    ours = random_weights(tmp_path, "a", 1)
    official = official_weights["small_aos"]
    with pytest.raises(
        XRefineError, match=rf"{official}: official XRefine weights \(AGPL-3.0\) cannot be averaged"
    ):
        averaging.main([ours, official], tmp_path / "out.pt")
    assert not (tmp_path / "out.pt").exists()


def test_cli_writes_the_average_and_fails_in_one_line(tmp_path, capsys):
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    out = tmp_path / "soup.pt"
    assert cli_main(["average-weights", str(a), str(b), "--output", str(out)]) == 0
    state_a, state_b = (torch.load(p, weights_only=True) for p in (a, b))
    averaged = torch.load(out, weights_only=True)
    assert all(
        torch.allclose(averaged[k], (state_a[k] + state_b[k]) / 2, rtol=0, atol=1e-7) for k in averaged
    )
    capsys.readouterr()
    assert cli_main(["average-weights", str(a), str(b), "--output", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"xrefine-sfm average-weights: error: {out}: already exists; pass --overwrite to replace it, or choose another name"
    ]
    assert (
        cli_main(
            [
                "average-weights",
                str(a),
                str(b),
                "--output",
                str(out),
                "--fractions",
                "0.9",
                "0.1",
                "--overwrite",
            ]
        )
        == 0
    )
    averaged = torch.load(out, weights_only=True)
    key = "encoder.conv1a.weight"
    assert torch.allclose(averaged[key], 0.9 * state_a[key] + 0.1 * state_b[key], rtol=0, atol=1e-7)
