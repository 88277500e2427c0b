"""Benchmark: refined keypoints per second of the n-view path vs. the official pairwise design.

For a track of length L (one reference + L-1 members), the n-view path encodes the reference once and reuses
its attention keys/values, once in fp32 (the algorithmic gain alone) and once at the engine's default precision
(bf16 convolutions on CPUs with AMX, what ``refine`` runs); the baseline evaluates every (reference, member) pair as the official code does:
both patches encoded, both attention directions through ``nn.MultiheadAttention``. Both run in the same
process with the same threads on the same random patches, so the ratio is meaningful on a noisy machine.
The "work ratio" column is the pairwise path's multiply-add count over the n-view path's (torch's
FlopCounterMode on one batch): the speed-up that sharing the reference alone gives at equal efficiency per
operation. Beyond it, a speed-up needs cheaper operations (the bf16 convolutions), not less work.

    python pipelines/bench_model.py --weights-dir ../shared/reference/weights --output bench_model.json
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from xrefine_sfm.network.inference import InferenceOptions, refine_tracks
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.weights import load_weights

TRACK_LENGTHS = (2, 4, 8, 16, 32)


class PairwiseBaseline(nn.Module):
    """The official design around the same weights: nn.MultiheadAttention, both patches encoded per pair."""

    def __init__(self, net: XRefineNet):
        super().__init__()
        self.net = copy.deepcopy(net)
        self.net.encoder.to(memory_format=torch.contiguous_format)  # as nn.Conv2d is by default
        self.attn = nn.ModuleList()
        for block in net.cross_attn_patch_blocks:
            mha = nn.MultiheadAttention(64, 4, batch_first=True)
            mha.load_state_dict(block.multihead_attn.state_dict())
            self.attn.append(mha)

    def forward(self, patch1: torch.Tensor, patch2: torch.Tensor) -> torch.Tensor:
        f1, f2 = self.net.encode(patch1), self.net.encode(patch2)
        for block, mha in zip(self.net.cross_attn_patch_blocks, self.attn):
            pq, pkv = block.learned_positional_encoding_query, block.learned_positional_encoding_kv
            n1 = mha(f1 + pq, f2 + pkv, f2, need_weights=False)[0] + f1
            n2 = mha(f2 + pq, f1 + pkv, f1, need_weights=False)[0] + f2
            f1, f2 = n1, n2
        return self.net.score_tokens(f2).delta


def best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def counted_flops(fn) -> int:
    """Multiply-add FLOPs (convolutions and matrix products) of one call of ``fn``."""
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def measure(net: XRefineNet, track_length: int, members: int, batch_size: int | None, repeats: int) -> dict:
    rng = np.random.default_rng(track_length)
    num_tracks = max(1, members // (track_length - 1))
    member_track = np.repeat(np.arange(num_tracks), track_length - 1)
    refs = rng.integers(0, 256, (num_tracks, 1, 11, 11), dtype=np.uint8)
    mems = rng.integers(0, 256, (len(member_track), 1, 11, 11), dtype=np.uint8)
    exact, default = InferenceOptions(batch_size, precision="fp32"), InferenceOptions(batch_size)
    batch_size = exact.resolved_batch_size(torch.device("cpu"), net)
    nview_fp32 = best_time(lambda: refine_tracks(net, refs, mems, member_track, exact), repeats)
    nview_default = best_time(lambda: refine_tracks(net, refs, mems, member_track, default), repeats)

    baseline = PairwiseBaseline(net).eval()
    ref_t = torch.from_numpy(refs).float() / 255
    mem_t = torch.from_numpy(mems).float() / 255
    track_t = torch.from_numpy(member_track)

    @torch.inference_mode()
    def run_baseline():
        for start in range(0, len(member_track), batch_size):
            stop = start + batch_size
            baseline(ref_t[track_t[start:stop]], mem_t[start:stop])

    pairwise = best_time(run_baseline, repeats)
    first = slice(0, batch_size)
    first_tracks, local_track = torch.unique(track_t[first], return_inverse=True)
    work_ratio = counted_flops(lambda: baseline(ref_t[track_t[first]], mem_t[first])) / counted_flops(
        lambda: net.refine_members(ref_t[first_tracks], mem_t[first], local_track)
    )
    n = len(member_track)
    return {
        "track_length": track_length,
        "refined": n,
        "batch_size": batch_size,
        "work_ratio": work_ratio,
        "nview_fp32_kps_per_s": n / nview_fp32,
        "nview_default_kps_per_s": n / nview_default,
        "pairwise_kps_per_s": n / pairwise,
        "speedup_fp32": pairwise / nview_fp32,
        "speedup_default": pairwise / nview_default,
    }


def main(
    weights: dict[str, Path | None],
    members: int,
    batch_size: int | None,
    repeats: int,
    threads: int | None,
    output: Path | None,
) -> list[dict]:
    if threads:
        torch.set_num_threads(threads)
    precision = InferenceOptions().resolved_precision(torch.device("cpu"))
    print(f"default precision of the encoder on this CPU: {precision}; {torch.get_num_threads()} threads")
    rows = []
    for variant, path in weights.items():
        net = load_weights(path) if path else XRefineNet(variant, "second").eval()
        for length in TRACK_LENGTHS:
            row = {"variant": variant, **measure(net, length, members, batch_size, repeats)}
            rows.append(row)
            print(
                f"{variant:6s} L={length:3d}  n-view fp32 {row['nview_fp32_kps_per_s']:7.0f}  "
                f"n-view {precision} {row['nview_default_kps_per_s']:7.0f}  "
                f"pairwise {row['pairwise_kps_per_s']:7.0f} kp/s   speed-up {row['speedup_fp32']:.2f}x / "
                f"{row['speedup_default']:.2f}x (work ratio {row['work_ratio']:.2f}x)",
                flush=True,
            )
    print(
        f"\n| variant | track length | n-view fp32 kp/s | n-view default ({precision} encoder) kp/s | "
        "pairwise (official design, fp32) kp/s | work ratio | speed-up fp32 | speed-up default |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['variant']} | {r['track_length']} | {r['nview_fp32_kps_per_s']:.0f} | "
            f"{r['nview_default_kps_per_s']:.0f} | {r['pairwise_kps_per_s']:.0f} | {r['work_ratio']:.2f}x | "
            f"{r['speedup_fp32']:.2f}x | "
            f"{r['speedup_default']:.2f}x |"
        )
    if output:
        output.write_text(
            json.dumps(
                {
                    "threads": torch.get_num_threads(),
                    "members": members,
                    "default_precision": precision,
                    "rows": rows,
                },
                indent=2,
            )
        )
        print(f"wrote {output}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--weights-dir",
        type=Path,
        default=None,
        help="folder with the official *_adjust_only_second_keypoint.pth files "
        "(default: random weights, which time the same)",
    )
    parser.add_argument("--members", type=int, default=16384, help="refined keypoints per measurement")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="members per forward pass, the same for both paths (default: the engine's CPU "
        "default for the variant)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (the best is kept)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--output", type=Path, default=Path("bench_model.json"), help="JSON result file")
    args = parser.parse_args()
    names = {
        "small": "xrefine_small_general_adjust_only_second_keypoint.pth",
        "large": "xrefine_large_general_adjust_only_second_keypoint.pth",
    }
    main(
        {v: (args.weights_dir / n if args.weights_dir else None) for v, n in names.items()},
        args.members,
        args.batch_size,
        args.repeats,
        args.threads,
        args.output,
    )
