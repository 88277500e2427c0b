"""The XRefine network (Schmid & Hagemann, 3DV 2026), written from the published description.

A shared convolutional encoder turns an 11x11 patch into SxS tokens (S = 3 small, 5 large), cross-attention
exchanges information between the two patches, and a score-map head with a soft-argmax gives a sub-pixel
offset of each keypoint from the centre of its patch's centre pixel.

Two heads share this architecture:
- ``two-view``: both keypoints move (``delta1`` and ``delta2``).
- ``second``: "adjust only the second keypoint"; the first (reference) stays fixed, only ``delta2`` is computed.

Besides the pairwise ``forward`` (numerically the official model), the network offers the n-view path
``refine_members``: a track's reference patch is encoded once and its attention keys/values are reused for
every member of the track. That is why this module does not use ``nn.MultiheadAttention``: attention over
9 or 25 tokens is a pair of batched matrix products, and splitting the packed projections lets the
reference side be computed once.

Tensor shapes: patches ``[N, C, 11, 11]`` (C = 1 gray or 3 RGB), tokens ``[N, S*S, 64]``, deltas ``[N, 2]``
in (x, y) order and input-image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

PATCH_SIZE = 11
FEATURE_DIM = 64
NUM_HEADS = 4
HEADS = ("second", "two-view")
VARIANTS = ("small", "large")
# Soft-argmax normaliser epsilon of the published model (keeps the weights summing to slightly under 1).
SOFTARGMAX_EPS = 1e-6
RGB_TO_GRAY = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class VariantConfig:
    num_attention_blocks: int
    conv1b_padding: int
    score_size: int  # S: side of the token grid / score map

    @property
    def delta_scale(self) -> float:
        """Pixels per score-map cell: the 11x11 patch radius (5) over the score-map radius."""
        return (PATCH_SIZE // 2) / (self.score_size // 2)


VARIANT_CONFIGS = {
    "small": VariantConfig(num_attention_blocks=1, conv1b_padding=0, score_size=3),
    "large": VariantConfig(num_attention_blocks=3, conv1b_padding=1, score_size=5),
}


def to_gray(patches: torch.Tensor) -> torch.Tensor:
    """RGB -> gray with the weights the network was trained with; 1-channel patches pass through."""
    if patches.shape[-3] == 1:
        return patches
    if patches.shape[-3] != 3:
        raise ValueError(f"patches must have 1 or 3 channels, got {patches.shape[-3]}")
    r, g, b = patches.unbind(-3)
    return (RGB_TO_GRAY[0] * r + RGB_TO_GRAY[1] * g + RGB_TO_GRAY[2] * b).unsqueeze(-3)


class Encoder(nn.Module):
    """Five 3x3 convolutions: 11x11 patch -> 64 x S x S feature map (no normalisation, no final ReLU)."""

    def __init__(self, conv1b_padding: int):
        super().__init__()
        self.conv1a = nn.Conv2d(1, 16, 3, padding=0)
        self.conv1b = nn.Conv2d(16, 16, 3, padding=conv1b_padding)
        self.conv2a = nn.Conv2d(16, 64, 3, padding=0)
        self.conv2b = nn.Conv2d(64, 64, 3, padding=1)
        self.conv3 = nn.Conv2d(64, 64, 3, padding=0)

    def forward(self, gray: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1a(gray))
        x = F.relu(self.conv1b(x))
        x = F.relu(self.conv2a(x))
        x = F.relu(self.conv2b(x))
        return self.conv3(x)


class PackedProjections(nn.Module):
    """The parameters of a 4-head attention in the layout of ``nn.MultiheadAttention`` (so checkpoints load)."""

    def __init__(self, dim: int = FEATURE_DIM):
        super().__init__()
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)


def softmax_last(x: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis, written out: on rows of 9 or 25 it is ~4x faster than torch's kernel on CPU."""
    e = torch.exp(x - x.amax(dim=-1, keepdim=True))
    return e / e.sum(dim=-1, keepdim=True)


def split_heads(x: torch.Tensor) -> torch.Tensor:
    """[N, T, 64] -> [N, heads, T, 16]."""
    n, t, _ = x.shape
    return x.view(n, t, NUM_HEADS, FEATURE_DIM // NUM_HEADS).transpose(1, 2)


class CrossAttentionBlock(nn.Module):
    """Att(Q, KV) = out_proj(softmax(q k^T / sqrt(16)) v) + Q, positional encodings on q and k only.

    The same block serves both directions of a pair. There is no LayerNorm and no MLP.
    """

    def __init__(self, num_tokens: int):
        super().__init__()
        self.learned_positional_encoding_query = nn.Parameter(torch.zeros(1, num_tokens, FEATURE_DIM))
        self.learned_positional_encoding_kv = nn.Parameter(torch.zeros(1, num_tokens, FEATURE_DIM))
        self.multihead_attn = PackedProjections()

    def query(self, x: torch.Tensor) -> torch.Tensor:
        w, b = self.multihead_attn.in_proj_weight, self.multihead_attn.in_proj_bias
        return split_heads(F.linear(x + self.learned_positional_encoding_query, w[:FEATURE_DIM], b[:FEATURE_DIM]))

    def keys_values(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w, b = self.multihead_attn.in_proj_weight, self.multihead_attn.in_proj_bias
        d = FEATURE_DIM
        k = F.linear(x + self.learned_positional_encoding_kv, w[d:2 * d], b[d:2 * d])
        v = F.linear(x, w[2 * d:], b[2 * d:])
        return split_heads(k), split_heads(v)

    def attend(self, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Attention output for raw queries ``x`` [N, T, 64] with projected q [N,h,T,16] and k/v [N,h,T,16]."""
        scores = torch.matmul(q, k.transpose(-1, -2)) * (FEATURE_DIM // NUM_HEADS) ** -0.5
        mixed = torch.matmul(softmax_last(scores), v)  # [N, h, T, 16]
        mixed = mixed.transpose(1, 2).reshape(x.shape)
        return self.multihead_attn.out_proj(mixed) + x

    def forward(self, queries: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.attend(queries, self.query(queries), *self.keys_values(context))


class ScoreMapHead(nn.Module):
    """ReLU -> 3x3 conv to one channel -> tanh: a score per token, bounded to (-1, 1)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(FEATURE_DIM, 1, 3, padding=1)

    def forward(self, feature_map: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.conv(F.relu(feature_map)))


@dataclass
class RefinementOutput:
    """The second keypoint's offset and what the score map says about how sure the network is."""

    delta: torch.Tensor  # [N, 2] (x, y) pixels from the centre of the patch's centre pixel
    weights: torch.Tensor  # [N, S*S] soft-argmax weights (row-major, sum slightly below 1)

    @property
    def confidence(self) -> torch.Tensor:
        """How peaked the score map is, 0 (flat) to 1 (as peaked as the network can make it).

        The scores are tanh-bounded to (-1, 1), so the sharpest attainable map is one cell at +1 and all
        others at -1; its entropy is the floor. Confidence = (H_max - H) / (H_max - H_floor), clamped.
        """
        p = self.weights / self.weights.sum(dim=-1, keepdim=True)
        entropy = -(p * torch.log(p.clamp_min(1e-12))).sum(dim=-1)
        n = p.shape[-1]
        peak = torch.tensor([1.0] + [-1.0] * (n - 1), dtype=p.dtype, device=p.device).softmax(0)
        floor = -(peak * torch.log(peak)).sum()
        ceiling = torch.log(torch.tensor(float(n), dtype=p.dtype, device=p.device))
        return ((ceiling - entropy) / (ceiling - floor)).clamp(0.0, 1.0)


class XRefineNet(nn.Module):
    """XRefine for 11x11 patch pairs. ``head`` is ``"second"`` or ``"two-view"``; ``variant`` ``"small"``/``"large"``."""

    def __init__(self, variant: str = "small", head: str = "second", inputs_normalized: bool = True):
        super().__init__()
        if variant not in VARIANT_CONFIGS:
            raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose from {HEADS}")
        self.variant, self.head = variant, head
        self.config = VARIANT_CONFIGS[variant]
        # False: patches are 0..255 and are divided by 255 inside the network (the official option of that name).
        self.inputs_normalized = inputs_normalized
        self.metadata: dict = {}  # filled by the weight loaders: source file, provenance
        num_tokens = self.config.score_size ** 2
        # channels_last weights make oneDNN's convolutions on 11x11 inputs ~25% faster on CPU; same numbers.
        self.encoder = Encoder(self.config.conv1b_padding).to(memory_format=torch.channels_last)
        self.score_map_head = ScoreMapHead()
        self.cross_attn_patch_blocks = nn.ModuleList(
            CrossAttentionBlock(num_tokens) for _ in range(self.config.num_attention_blocks))
        s = self.config.score_size
        ys, xs = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
        self.register_buffer("grid_xy", torch.stack([xs.flatten(), ys.flatten()], -1).float(), persistent=False)

    # --- building blocks -------------------------------------------------------------------------------
    def encode(self, patches: torch.Tensor) -> torch.Tensor:
        """[N, C, 11, 11] -> tokens [N, S*S, 64] (row-major: token = y * S + x)."""
        if not self.inputs_normalized:
            patches = patches / 255.0
        features = self.encoder(to_gray(patches))
        return features.flatten(2).transpose(1, 2)

    def score_tokens(self, tokens: torch.Tensor) -> RefinementOutput:
        """Score map -> soft-argmax -> delta in pixels from the patch centre."""
        s = self.config.score_size
        feature_map = tokens.transpose(1, 2).reshape(tokens.shape[0], FEATURE_DIM, s, s)
        scores = self.score_map_head(feature_map).flatten(1)  # [N, S*S]
        exp = torch.exp(scores - scores.max(dim=-1, keepdim=True).values)
        weights = exp / (exp.sum(dim=-1, keepdim=True) + SOFTARGMAX_EPS)
        expected = weights @ self.grid_xy.to(weights.dtype)  # [N, 2] (x, y)
        delta = (expected - (s - 1) / 2) * self.config.delta_scale
        return RefinementOutput(delta=delta, weights=weights)

    def exchange(self, tokens1: torch.Tensor, tokens2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All attention blocks, both directions updated simultaneously."""
        for block in self.cross_attn_patch_blocks:
            tokens1, tokens2 = block(tokens1, tokens2), block(tokens2, tokens1)
        return tokens1, tokens2

    # --- pairwise (the official computation) -----------------------------------------------------------
    def forward(self, patch1: torch.Tensor, patch2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pairwise deltas. Patches ``[..., C, 11, 11]`` (any leading batch dims); returns two ``[..., 2]``.

        With the ``second`` head, ``delta1`` is zero and patch 1's score map is never computed.
        """
        lead = patch1.shape[:-3]
        p1 = patch1.reshape(-1, *patch1.shape[-3:])
        p2 = patch2.reshape(-1, *patch2.shape[-3:])
        tokens1, tokens2 = self.exchange(self.encode(p1), self.encode(p2))
        delta2 = self.score_tokens(tokens2).delta
        delta1 = torch.zeros_like(delta2) if self.head == "second" else self.score_tokens(tokens1).delta
        return delta1.reshape(*lead, 2), delta2.reshape(*lead, 2)

    # --- n-view path -----------------------------------------------------------------------------------
    def refine_members(self, reference_patches: torch.Tensor, member_patches: torch.Tensor,
                       member_track: torch.Tensor) -> RefinementOutput:
        """Deltas of every track member towards its track's reference (the reference stays fixed).

        ``reference_patches`` [T, C, 11, 11] holds one patch per track, ``member_patches`` [M, C, 11, 11] the
        members, and ``member_track`` [M] (long) the track index of each member. Identical to calling
        ``forward(reference_patches[member_track], member_patches)[1]``, but the reference is encoded once
        per track and, in the first block, its keys/values and query projection are shared by all members.
        The last block only updates the member side, since nothing reads the reference side afterwards.
        """
        ref_tokens = self.encode(reference_patches)
        member_tokens = self.encode(member_patches)
        blocks = self.cross_attn_patch_blocks
        first = blocks[0]
        ref_k, ref_v = first.keys_values(ref_tokens)
        new_member = first.attend(member_tokens, first.query(member_tokens),
                                  ref_k[member_track], ref_v[member_track])
        if len(blocks) > 1:
            # From here on the reference side depends on the member, so it is computed per pair.
            mem_k, mem_v = first.keys_values(member_tokens)
            ref_q = first.query(ref_tokens)
            new_ref = first.attend(ref_tokens[member_track], ref_q[member_track], mem_k, mem_v)
            member_tokens = new_member
            for block in blocks[1:-1]:
                new_ref, member_tokens = block(new_ref, member_tokens), block(member_tokens, new_ref)
            new_member = blocks[-1](member_tokens, new_ref)
        return self.score_tokens(new_member)
