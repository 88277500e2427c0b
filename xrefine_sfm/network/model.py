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

from . import HEADS

PATCH_SIZE = 11
FEATURE_DIM = 64
NUM_HEADS = 4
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
        # In-place ReLUs: the same numbers without a second pass over fresh memory (~10% faster on CPU).
        x = F.relu_(self.conv1a(gray))
        x = F.relu_(self.conv1b(x))
        x = F.relu_(self.conv2a(x))
        x = F.relu_(self.conv2b(x))
        return self.conv3(x)


class PackedProjections(nn.Module):
    """The parameters of a 4-head attention in the layout of ``nn.MultiheadAttention`` (so checkpoints load)."""

    def __init__(self, dim: int = FEATURE_DIM):
        super().__init__()
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)


HEAD_DIM = FEATURE_DIM // NUM_HEADS


def softmax_last(x: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis. On CPU, for the small model's rows of 9 the written-out form is ~15% faster
    than torch's kernel end to end; for the large model's rows of 25 torch's kernel is ~10% faster."""
    if x.shape[-1] > 16:
        return torch.softmax(x, dim=-1)
    e = torch.exp(x - x.amax(dim=-1, keepdim=True))
    return e / e.sum(dim=-1, keepdim=True)


class CrossAttentionBlock(nn.Module):
    """Att(Q, KV) = out_proj(softmax(q k^T / sqrt(16)) v) + Q, positional encodings on q and k only.

    The same block serves both directions of a pair. There is no LayerNorm and no MLP. The positional
    encodings are folded into per-token biases, (x + p) W^T + b = x W^T + (p W^T + b), so that all the
    projections of one side are a single matrix product.
    """

    def __init__(self, num_tokens: int):
        super().__init__()
        self.learned_positional_encoding_query = nn.Parameter(torch.zeros(1, num_tokens, FEATURE_DIM))
        self.learned_positional_encoding_kv = nn.Parameter(torch.zeros(1, num_tokens, FEATURE_DIM))
        self.multihead_attn = PackedProjections()

    def token_bias(self) -> torch.Tensor:
        """[T, 192]: the biases of q, k and v per token, positional encodings included."""
        w, b = self.multihead_attn.in_proj_weight, self.multihead_attn.in_proj_bias
        d = FEATURE_DIM
        q = self.learned_positional_encoding_query[0] @ w[:d].T
        k = self.learned_positional_encoding_kv[0] @ w[d : 2 * d].T
        return torch.cat([q, k, torch.zeros_like(q)], dim=-1) + b

    def project(self, x: torch.Tensor, parts: str = "qkv") -> torch.Tensor:
        """Projections of tokens ``x`` [N, T, 64]: ``parts`` "q", "kv" or "qkv", stacked as [parts, N, h, T, 16]."""
        first, count = {"q": (0, 1), "kv": (1, 2), "qkv": (0, 3)}[parts]
        rows = slice(first * FEATURE_DIM, (first + count) * FEATURE_DIM)
        y = torch.matmul(x, self.multihead_attn.in_proj_weight[rows].T) + self.token_bias()[:, rows]
        n, t, _ = y.shape
        return y.view(n, t, count, NUM_HEADS, HEAD_DIM).permute(2, 0, 3, 1, 4).contiguous()

    def attend(self, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Attention output for raw queries ``x`` [N, T, 64] with projected q [N,h,T,16] and k/v [N,h,T,16]."""
        scores = torch.matmul(q, k.transpose(-1, -2)) * HEAD_DIM**-0.5
        mixed = torch.matmul(softmax_last(scores), v)  # [N, h, T, 16]
        mixed = mixed.transpose(1, 2).reshape(x.shape)
        return self.multihead_attn.out_proj(mixed) + x

    def forward(self, queries: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.attend(queries, self.project(queries, "q")[0], *self.project(context, "kv"))

    def exchange(self, tokens1: torch.Tensor, tokens2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both directions at once (each side attends to the other's input): one projection per side."""
        q1, k1, v1 = self.project(tokens1)
        q2, k2, v2 = self.project(tokens2)
        return self.attend(tokens1, q1, k2, v2), self.attend(tokens2, q2, k1, v1)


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
        num_tokens = self.config.score_size**2
        # channels_last weights make oneDNN's convolutions on 11x11 inputs ~25% faster on CPU; same numbers.
        self.encoder = Encoder(self.config.conv1b_padding).to(memory_format=torch.channels_last)
        self.score_map_head = ScoreMapHead()
        self.cross_attn_patch_blocks = nn.ModuleList(
            CrossAttentionBlock(num_tokens) for _ in range(self.config.num_attention_blocks)
        )
        s = self.config.score_size
        ys, xs = torch.meshgrid(torch.arange(s), torch.arange(s), indexing="ij")
        self.register_buffer(
            "grid_xy", torch.stack([xs.flatten(), ys.flatten()], -1).float(), persistent=False
        )

    # --- building blocks -------------------------------------------------------------------------------
    def encode(self, patches: torch.Tensor, compute_dtype: torch.dtype | None = None) -> torch.Tensor:
        """[N, C, 11, 11] -> tokens [N, S*S, 64] (row-major: token = y * S + x), in the dtype of ``patches``.

        ``compute_dtype`` (bf16/fp16) runs only the convolutions at that precision: they are ~90% of the work
        and tolerate it (measured: median 0.007 px change of the small model's deltas), while attention and
        the soft-argmax stay in full precision, where rounding would move the result more.
        """
        if not self.inputs_normalized:
            patches = patches / 255.0
        gray = to_gray(patches)
        if compute_dtype is None or compute_dtype == gray.dtype:
            features = self.encoder(gray)
        else:
            with torch.autocast(gray.device.type, dtype=compute_dtype):
                features = self.encoder(gray)
            features = features.to(gray.dtype)
        # The encoder's channels_last output is already laid out as [N, S, S, 64]: this is a free view.
        return features.permute(0, 2, 3, 1).reshape(features.shape[0], -1, FEATURE_DIM)

    def score_tokens(self, tokens: torch.Tensor) -> RefinementOutput:
        """Score map -> soft-argmax -> delta in pixels from the patch centre."""
        s = self.config.score_size
        feature_map = tokens.reshape(tokens.shape[0], s, s, FEATURE_DIM).permute(
            0, 3, 1, 2
        )  # channels_last view
        scores = self.score_map_head(feature_map).flatten(1)  # [N, S*S]
        exp = torch.exp(scores - scores.max(dim=-1, keepdim=True).values)
        weights = exp / (exp.sum(dim=-1, keepdim=True) + SOFTARGMAX_EPS)
        expected = weights @ self.grid_xy.to(weights.dtype)  # [N, 2] (x, y)
        delta = (expected - (s - 1) / 2) * self.config.delta_scale
        return RefinementOutput(delta=delta, weights=weights)

    def exchange(self, tokens1: torch.Tensor, tokens2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All attention blocks, both directions updated simultaneously."""
        for block in self.cross_attn_patch_blocks:
            tokens1, tokens2 = block.exchange(tokens1, tokens2)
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
    def refine_members(
        self,
        reference_patches: torch.Tensor,
        member_patches: torch.Tensor,
        member_track: torch.Tensor,
        compute_dtype: torch.dtype | None = None,
    ) -> RefinementOutput:
        """Deltas of every track member towards its track's reference (the reference stays fixed).

        ``reference_patches`` [T, C, 11, 11] holds one patch per track, ``member_patches`` [M, C, 11, 11] the
        members, and ``member_track`` [M] (long) the track index of each member. Identical to calling
        ``forward(reference_patches[member_track], member_patches)[1]``, but the reference is encoded once
        per track and, in the first block, its keys/values and query projection are shared by all members.
        The last block only updates the member side, since nothing reads the reference side afterwards.
        ``compute_dtype`` as in ``encode``.
        """
        ref_tokens = self.encode(reference_patches, compute_dtype)
        member_tokens = self.encode(member_patches, compute_dtype)
        blocks = list(self.cross_attn_patch_blocks)
        first = blocks[0]
        if len(blocks) == 1:  # only the member side is ever read
            q = first.project(member_tokens, "q")[0]
            k, v = first.project(ref_tokens, "kv")[:, member_track].unbind(0)
            return self.score_tokens(first.attend(member_tokens, q, k, v))
        # From the second block on the reference side depends on the member, so it is computed per pair.
        q_ref, k_ref, v_ref = first.project(ref_tokens)[:, member_track].unbind(0)
        q_mem, k_mem, v_mem = first.project(member_tokens)
        ref_side = first.attend(ref_tokens[member_track], q_ref, k_mem, v_mem)
        member_side = first.attend(member_tokens, q_mem, k_ref, v_ref)
        for block in blocks[1:-1]:
            ref_side, member_side = block.exchange(ref_side, member_side)
        # The last block only updates the member side: nothing reads the reference side afterwards.
        return self.score_tokens(blocks[-1](member_side, ref_side))
