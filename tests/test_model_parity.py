"""Parity with the official XRefine checkpoints on golden vectors made by running the official code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xrefine_sfm.network.inference import image_to_tensor, refine_pair
from xrefine_sfm.network.patches import extract_patches, patches_to_tensor
from xrefine_sfm.network.weights import load_weights

pytestmark = pytest.mark.parity
MODELS = ["small_general", "small_aos", "large_general", "large_aos"]
ATOL_F32 = 2e-5
ATOL_F64 = 1e-9


@pytest.fixture(scope="module")
def golden(reference_dir):
    return (
        np.load(reference_dir / "golden" / "xrefine_golden_patch_level.npz"),
        np.load(reference_dir / "golden" / "xrefine_golden_image_level.npz"),
    )


@pytest.fixture(scope="module", params=MODELS)
def models(request, official_weights):
    model = load_weights(official_weights[request.param])
    model64 = load_weights(official_weights[request.param]).double()
    return request.param, model, model64


def test_variant_and_head_from_official_file(models):
    key, model, _ = models
    assert model.variant == key.split("_")[0]
    assert model.head == ("second" if key.endswith("aos") else "two-view")


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_patch_level(golden, models, precision):
    patch_golden, _ = golden
    key, model32, model64 = models
    model, dtype, atol, suffix = (
        (model32, torch.float32, ATOL_F32, "")
        if precision == "f32"
        else (model64, torch.float64, ATOL_F64, "_f64")
    )
    p1 = patches_to_tensor(patch_golden["patch1_u8"][:, None], dtype)
    p2 = patches_to_tensor(patch_golden["patch2_u8"][:, None], dtype)
    with torch.inference_mode():
        d1, d2 = model(p1.view(1, 32, 1, 11, 11), p2.view(1, 32, 1, 11, 11))  # official [B, N, C, 11, 11]
    np.testing.assert_allclose(d1[0].numpy(), patch_golden[f"{key}_delta1{suffix}"], rtol=0, atol=atol)
    np.testing.assert_allclose(d2[0].numpy(), patch_golden[f"{key}_delta2{suffix}"], rtol=0, atol=atol)
    if key.endswith("aos"):
        assert not d1.any()


def test_patch_level_intermediates(golden, models):
    """Encoder output of both patches and the score map of patch 2 match the official intermediates."""
    patch_golden, _ = golden
    key, model, _ = models
    n = patch_golden[f"{key}_dbg_enc1"].shape[0]
    p1 = patches_to_tensor(patch_golden["patch1_u8"][:n, None])
    p2 = patches_to_tensor(patch_golden["patch2_u8"][:n, None])
    with torch.inference_mode():
        e1, e2 = model.encode(p1), model.encode(p2)
        a1, a2 = model.exchange(e1, e2)
    s = model.config.score_size
    np.testing.assert_allclose(
        e1.transpose(1, 2).reshape(n, 64, s, s).numpy(), patch_golden[f"{key}_dbg_enc1"], rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(
        e2.transpose(1, 2).reshape(n, 64, s, s).numpy(), patch_golden[f"{key}_dbg_enc2"], rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(
        a1.transpose(1, 2).numpy(), patch_golden[f"{key}_dbg_attn1"], rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(
        a2.transpose(1, 2).numpy(), patch_golden[f"{key}_dbg_attn2"], rtol=1e-5, atol=1e-4
    )


@pytest.mark.parametrize("scene", ["noise", "smooth"])
@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_image_level(golden, models, scene, precision):
    _, image_golden = golden
    key, model32, model64 = models
    a, b = image_to_tensor(image_golden[f"{scene}_a"]), image_to_tensor(image_golden[f"{scene}_b"])
    kp1, kp2 = image_golden[f"kp_{scene}_1"], image_golden[f"kp_{scene}_2"]
    if precision == "f32":
        r1, r2 = refine_pair(model32, a, b, kp1, kp2)
        atol, suffix = ATOL_F32, ""
        assert r1.dtype == np.float32 and r2.dtype == np.float32
    else:
        r1, r2 = refine_pair(model64, a.double(), b.double(), kp1.astype(np.float64), kp2.astype(np.float64))
        atol, suffix = ATOL_F64, "_f64"
    np.testing.assert_allclose(r1, image_golden[f"{scene}_{key}_ref1{suffix}"], rtol=0, atol=atol)
    np.testing.assert_allclose(r2, image_golden[f"{scene}_{key}_ref2{suffix}"], rtol=0, atol=atol)
    if key.endswith("aos"):
        np.testing.assert_array_equal(r1, kp1)  # the reference is returned exactly as given


@pytest.mark.parametrize("key", ["small_general", "small_aos"])
def test_image_level_rgb(golden, official_weights, key):
    """RGB patches are turned gray inside the network with the training weights (0.299, 0.587, 0.114)."""
    _, image_golden = golden
    model = load_weights(official_weights[key])
    a = image_to_tensor(np.moveaxis(image_golden["rgb_a"], 0, -1))
    b = image_to_tensor(np.moveaxis(image_golden["rgb_b"], 0, -1))
    r1, r2 = refine_pair(model, a, b, image_golden["kp_smooth_1"], image_golden["kp_smooth_2"])
    np.testing.assert_allclose(r1, image_golden[f"rgb_{key}_ref1"], atol=ATOL_F32)
    np.testing.assert_allclose(r2, image_golden[f"rgb_{key}_ref2"], atol=ATOL_F32)


def test_image_level_unnormalized_inputs(golden, official_weights):
    """The 0..255 option: the network divides by 255 itself."""
    _, image_golden = golden
    model = load_weights(official_weights["small_general"])
    model.inputs_normalized = False
    a = image_to_tensor(image_golden["smooth_a"], normalized=False)
    b = image_to_tensor(image_golden["smooth_b"], normalized=False)
    r1, r2 = refine_pair(model, a, b, image_golden["kp_smooth_1"], image_golden["kp_smooth_2"])
    np.testing.assert_allclose(r1, image_golden["smooth_small_general_unnormalized_ref1"], atol=ATOL_F32)
    np.testing.assert_allclose(r2, image_golden["smooth_small_general_unnormalized_ref2"], atol=ATOL_F32)


@pytest.mark.parametrize("key", ["small_general", "small_aos"])
def test_out_of_image_keypoints(golden, official_weights, key):
    """Keypoints outside the image: trunc+clamp patch centre, floor+0.5 base, as the official code does."""
    _, image_golden = golden
    model = load_weights(official_weights[key])
    a, b = image_to_tensor(image_golden["smooth_a"]), image_to_tensor(image_golden["smooth_b"])
    kp1, kp2 = image_golden["kp_oob_1"], image_golden["kp_oob_2"]
    np.testing.assert_array_equal(
        extract_patches(image_golden["smooth_a"], kp1)[:, 0], image_golden["oob_patches1_u8"]
    )
    r1, r2 = refine_pair(model, a, b, kp1, kp2)
    np.testing.assert_allclose(r1, image_golden[f"oob_{key}_ref1"], atol=ATOL_F32)
    np.testing.assert_allclose(r2, image_golden[f"oob_{key}_ref2"], atol=ATOL_F32)


@pytest.mark.parametrize("scene", ["noise", "smooth"])
def test_patch_extraction_matches_official(golden, scene):
    _, image_golden = golden
    for side, image in (("1", f"{scene}_a"), ("2", f"{scene}_b")):
        patches = extract_patches(image_golden[image], image_golden[f"kp_{scene}_{side}"])
        np.testing.assert_array_equal(patches[:, 0], image_golden[f"{scene}_patches{side}_u8"])
        torch_patches = extract_patches(
            torch.from_numpy(image_golden[image])[None], image_golden[f"kp_{scene}_{side}"]
        )
        np.testing.assert_array_equal(torch_patches[:, 0].numpy(), image_golden[f"{scene}_patches{side}_u8"])
