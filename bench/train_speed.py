"""Training throughput: baseline vs FOCA(Imp) (fm+imp) vs FOCA (fm+exp+imp) step time, in one run, interleaved.

    python bench/train_speed.py [--steps 60] [--batch 64] [--repeats 3]

Uses the default policy sizes and V's feature shape with random features (step time does not depend on
their values), and the training loop's step (losses, backward, gradient clipping, AdamW). Rounds alternate
the methods so machine noise hits them alike; the ratio of medians is the figure of merit (target: FOCA <=
1.15x the baseline, the paper's overhead is ~1.17x).

Why FOCA costs what it does here: F is compute-bound and its cost is linear in its tokens. The baseline's F
sees text_len + image tokens (50); FOCA adds n_exp + one r_imp per view (10 more, +20 %), plus the P_exp
decoder and the loss targets. The report prints these token counts beside the ratios. (In the paper's pi0
the prefix is ~800 tokens, so the same 10 tokens are ~1 %.)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from dreamfoca.pipeline.config import load_config
from dreamfoca.policy.data import FutureSpec, PolicyData, sample_batch
from dreamfoca.policy.losses import LossWeights
from dreamfoca.policy.model import VLA
from stages.policy import loss_weights, policy_config


def synthetic_data(frames: int = 4000, length: int = 50, channels: int = 32) -> PolicyData:
    g = torch.Generator().manual_seed(0)
    starts = np.arange(0, frames, length)
    return PolicyData(grids=torch.randn(frames, 2, channels, 8, 8, generator=g), state=torch.randn(frames, 4),
                      action=torch.rand(frames, 4) * 2 - 1, roi=torch.tensor([0.2, 0.1, 0.7, 0.6]).repeat(frames, 2, 1),
                      starts=starts, ends=np.minimum(starts + length, frames),
                      instructions=[f"put the cube {i % 10} on the plate" for i in range(len(starts))],
                      task_ids=np.arange(len(starts)) % 10)


def time_steps(model: VLA, data: PolicyData, terms, weights: LossWeights, future, batch: int, steps: int) -> float:
    from dreamfoca.policy.losses import policy_losses

    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    rng = np.random.default_rng(0)
    for i in range(steps + 5):
        if i == 5:
            start = time.perf_counter()
        b = sample_batch(data, batch, rng, model.cfg.chunk, future)
        loss = policy_losses(model, b, terms, weights)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return (time.perf_counter() - start) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=0, help="default: policy.batch")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, _ = load_config({})
    batch = args.batch or cfg.policy.batch
    data = synthetic_data(channels=cfg.vision.channels)
    future = FutureSpec(cfg.foca.gamma, cfg.foca.k_max, cfg.foca.future_frames)
    imp_terms, foca_terms = frozenset({"fm", "imp"}), frozenset({"fm", "exp", "imp"})
    runs = {"baseline": (policy_config(cfg), frozenset({"fm"}), None),
            "foca_imp": (policy_config(cfg, imp_terms), imp_terms, future),
            "foca": (policy_config(cfg, foca_terms), foca_terms, future)}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(args.repeats):
        for name, (pcfg, terms, future) in runs.items():
            torch.manual_seed(0)
            times[name].append(time_steps(VLA(pcfg), data, terms, loss_weights(cfg), future, batch, args.steps))
    med = {k: statistics.median(v) for k, v in times.items()}
    report = {"batch": batch, "steps_per_round": args.steps, "threads": args.threads,
              "step_seconds": {k: [round(x, 4) for x in v] for k, v in times.items()},
              "samples_per_second": {k: round(batch / v, 1) for k, v in med.items()},
              "f_tokens": {k: pcfg.sequence_length for k, (pcfg, _, _) in runs.items()},
              "foca_imp_over_baseline": round(med["foca_imp"] / med["baseline"], 3),
              "foca_over_baseline": round(med["foca"] / med["baseline"], 3)}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
