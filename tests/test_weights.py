"""Loading weights: official checkpoints, our format, and one clear error for every bad file."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
import torch

from xrefine_sfm import XRefineError
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.weights import load_weights, save_weights


def test_our_format_round_trip(tmp_path):
    torch.manual_seed(3)
    model = XRefineNet("large", "two-view")
    path = save_weights(model, tmp_path / "mine", provenance={"trained_on": "test"})
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["variant"] == "large" and meta["head"] == "two-view" and meta["patch_size"] == 11
    loaded = load_weights(path)
    assert (loaded.variant, loaded.head) == ("large", "two-view")
    for key, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key])
    assert load_weights(path, head="second").head == "second"


def test_missing_sidecar_and_bad_metadata(tmp_path):
    path = save_weights(XRefineNet("small"), tmp_path / "w")
    path.with_suffix(".json").write_text(json.dumps({"variant": "huge", "head": "second", "patch_size": 11}))
    with pytest.raises(XRefineError, match=r"w\.json: unknown variant"):
        load_weights(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(XRefineError, match=r"w\.pt: no metadata sidecar"):
        load_weights(path)


def test_wrong_shapes_and_missing_keys(tmp_path):
    path = save_weights(XRefineNet("small"), tmp_path / "w")
    state = torch.load(path, weights_only=True)
    state["encoder.conv1a.weight"] = torch.zeros(8, 1, 3, 3)
    del state["score_map_head.conv.bias"]
    torch.save(state, path)
    with pytest.raises(XRefineError) as err:
        load_weights(path)
    message = str(err.value)
    assert (
        str(path) in message and "score_map_head.conv.bias" in message and "encoder.conv1a.weight" in message
    )
    assert "\n" not in message


def test_unknown_name_lists_what_to_pass(tmp_path):
    with pytest.raises(XRefineError, match="weights not found .*official .pth"):
        load_weights(tmp_path / "nope.pth")
    with pytest.raises(XRefineError, match="unknown head"):
        load_weights(tmp_path / "nope.pth", head="first")


def test_foreign_file_is_refused(tmp_path):
    path = tmp_path / "foreign.pth"
    path.write_bytes(b"this is not a checkpoint" * 10)
    with pytest.raises(XRefineError, match="foreign.pth: not a readable torch checkpoint"):
        load_weights(path)
    other = tmp_path / "other.pth"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(XRefineError, match="other.pth: not an XRefine checkpoint"):
        load_weights(other)


@pytest.mark.parity
def test_official_truncated_renamed_and_head_override(official_weights, tmp_path):
    source = official_weights["small_aos"]
    truncated = tmp_path / source.name
    truncated.write_bytes(source.read_bytes()[:400_000])
    with pytest.raises(XRefineError, match="not a readable torch checkpoint"):
        load_weights(truncated)
    renamed = tmp_path / "renamed.pth"
    shutil.copy(source, renamed)
    assert load_weights(renamed).head == "two-view"  # nothing in the file says otherwise
    assert load_weights(renamed, head="second").head == "second"
    large = load_weights(official_weights["large_general"])
    assert (large.variant, large.head) == ("large", "two-view")
    assert load_weights(source).metadata["provenance"]["epoch"] == 84


def test_checkpoint_with_code_is_refused(tmp_path):
    """weights_only loading: a pickle that would run code is refused, not executed."""
    path = tmp_path / "evil.pth"
    torch.save({"model": {}, "hook": XRefineError("x")}, path)
    with pytest.raises(XRefineError, match="evil.pth"):
        load_weights(path)


def test_shipped_weights_load_and_stay_small():
    from xrefine_sfm.network.weights import shipped_weights

    shipped = shipped_weights()
    assert set(shipped) >= {"xrefine_small_second", "xrefine_small_twoview"}
    for name, head in (("xrefine_small_second", "second"), ("xrefine_small_twoview", "two-view")):
        model = load_weights(name)
        assert (model.variant, model.head) == ("small", head)
        assert shipped[name].stat().st_size < 2_000_000
        meta = json.loads(shipped[name].with_suffix(".json").read_text())
        assert meta["provenance"]["kind"].startswith("trained from scratch")
        # weights are shipped by copying a snapshot and its sidecar by hand: they must belong together
        assert meta["sha256"] == hashlib.sha256(shipped[name].read_bytes()).hexdigest()
        assert meta["head"] == head and meta["provenance"]["config"]["head"] == head
