"""Initialisation for training from scratch.

PyTorch's default convolution init shrinks the signal at every layer; through the five encoder convolutions
the tokens of different patches differ by ~1e-3 of their size, so the score maps start identical for every
patch and training idles for hundreds of steps before the network "wakes up". He (Kaiming) init keeps
the activations' spread through the ReLU stack, so the loss falls from the first steps.
"""

from __future__ import annotations

import torch
from torch import nn

from ..network.model import XRefineNet

POSITIONAL_STD = 0.02  # small random positional encodings break the symmetry between token positions


@torch.no_grad()
def initialise(model: XRefineNet) -> XRefineNet:
    """Re-initialise ``model`` in place (uses torch's global RNG: seed it first)."""
    for name, module in model.encoder.named_children():
        if isinstance(module, nn.Conv2d):
            # conv3 has no ReLU after it: linear gain.
            nn.init.kaiming_normal_(module.weight, nonlinearity="linear" if name == "conv3" else "relu")
            nn.init.zeros_(module.bias)
    for block in model.cross_attn_patch_blocks:
        nn.init.normal_(block.learned_positional_encoding_query, std=POSITIONAL_STD)
        nn.init.normal_(block.learned_positional_encoding_kv, std=POSITIONAL_STD)
    head = model.score_map_head.conv
    nn.init.kaiming_normal_(head.weight, nonlinearity="relu")
    nn.init.zeros_(head.bias)
    return model
