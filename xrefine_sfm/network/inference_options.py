"""How the network runs (device, threads, batch size, precision): options without torch at import time,
so that every ``--help`` stays light; torch loads when a device or precision is resolved."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .. import XRefineError
from ..refinement.options import at_least, option, positive

if TYPE_CHECKING:
    import torch

    from .model import XRefineNet

# Member keypoints per forward pass. On CPU the activations should stay in the caches: about 9k tokens
# (measured on a 2-core Xeon: small, 9 tokens a patch, is fastest at 1024 patches; large, 25 tokens, at 256-512;
# four times as many is ~1.5x slower per patch). A GPU wants far larger batches.
CPU_TOKENS_PER_BATCH = 9216
DEFAULT_BATCH_SIZE_CUDA = 32768
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bf16 convolutions in hardware (AMX tiles): there they are ~4.5x faster than fp32;
    elsewhere bf16 is emulated and slower, so ``auto`` keeps fp32."""
    import torch

    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # torch >= 2.3
    return bool(probe and probe())


def resolve_device(name: str) -> torch.device:
    """ "cpu", "cuda[:N]" or "auto" (cuda when torch sees one) as a torch device, refusing a missing GPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise XRefineError(f"--device {name!r}: use cpu, cuda, cuda:N or auto") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise XRefineError("--device cuda was asked for but torch sees no CUDA device")
    return device


@dataclass
class InferenceOptions:
    """How to run the network; batch size, device and threads never change the result beyond float rounding,
    a low ``precision`` changes it by about a hundredth of a pixel."""

    batch_size: int | None = option(
        None,
        type=int,
        check=positive,
        help=f"keypoints per network call; unset: {CPU_TOKENS_PER_BATCH // 9} (small model) or "
        f"{CPU_TOKENS_PER_BATCH // 25} (large) on CPU, {DEFAULT_BATCH_SIZE_CUDA} on CUDA",
    )
    device: str = option(
        "cpu",
        choices=("cpu", "cuda", "auto"),
        check_choices=False,  # the library also takes cuda:N (resolve_device checks it)
        help="where the network runs (auto: cuda when available)",
    )
    threads: int | None = option(
        None,
        type=int,
        check=at_least(1, "must be at least 1 (leave it out for torch's choice)"),
        help="torch CPU threads (at least 1); unset: torch's choice",
    )
    # Attention and soft-argmax always run in fp32; only "fp32" reproduces the official model to float rounding.
    precision: str = option(
        "auto",
        choices=PRECISIONS,
        help="precision of the network's convolutions (attention always fp32). auto: bf16 on "
        "CPUs with AMX (about 4x faster convolutions, deltas change by ~0.01 px), else fp32; "
        "fp32 reproduces the official model exactly; fp16 is for CUDA",
    )

    def resolve_device(self) -> torch.device:
        return resolve_device(self.device)

    def resolved_precision(self, device: torch.device) -> str:
        """``precision`` with ``auto`` decided for this device: "fp32", "bf16" or "fp16"."""
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; choose from {', '.join(PRECISIONS)}")
        if self.precision == "auto":
            return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "fp32"
        if self.precision == "fp16" and device.type != "cuda":
            raise ValueError("precision fp16 needs --device cuda; on CPU use bf16 (AMX) or fp32")
        return self.precision

    def compute_dtype(self, device: torch.device) -> torch.dtype | None:
        """The encoder's low-precision dtype, or None for full precision."""
        import torch

        return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.resolved_precision(device))

    def resolved_batch_size(self, device: torch.device, model: XRefineNet) -> int:
        if self.batch_size:
            return self.batch_size
        if device.type == "cuda":
            return DEFAULT_BATCH_SIZE_CUDA
        return max(1, CPU_TOKENS_PER_BATCH // model.config.score_size**2)
