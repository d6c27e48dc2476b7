"""Training throughput: baseline vs FOCA(Imp) (fm+imp) vs FOCA (fm+exp+imp) step time, in one run, interleaved.

    python bench/train_speed.py [--rounds 12] [--steps 8] [--batch 64]

Uses the default policy sizes and V's feature shape with random features (step time does not depend on
their values), and the training loop's step (losses, backward, gradient clipping, the loop's fused AdamW).
Each round runs every method for `--steps` steps, so machine noise (this 2-core machine drifts by up to ±30 %
over minutes) hits them alike; the figure of merit is the median over rounds of each round's
FOCA / baseline ratio (target: FOCA <= 1.15x the baseline; the paper's overhead is 21 h vs 18 h ~ 1.17x).
Wall and process (CPU) time are both reported.

Why FOCA costs what it does here: F is compute-bound and its cost is linear in its tokens. The baseline's F
sees text_len + image tokens (50); FOCA adds n_exp + one r_imp per view, plus the P_exp decoder and the loss
targets. `foca_paper_ne8` is the paper's 4 explicit tokens per view with a 64-wide P_exp, for reference.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import numpy as np
import torch

from dreamfoca.pipeline.config import load_config
from dreamfoca.policy.configuration import FocaConfig, PolicyConfig, Terms
from dreamfoca.policy.data import PolicyData, sample_batch
from dreamfoca.policy.losses import policy_losses
from dreamfoca.policy.model import VLA
from dreamfoca.policy.train import policy_optimisation
from dreamfoca.training import gradient_step, make_optimizer

GATE = 1.15


def synthetic_data(frames: int = 4000, length: int = 50, channels: int = 32) -> PolicyData:
    g = torch.Generator().manual_seed(0)
    starts = np.arange(0, frames, length)
    return PolicyData(grids=torch.randn(frames, 2, channels, 8, 8, generator=g), state=torch.randn(frames, 4),
                      action=torch.rand(frames, 4) * 2 - 1, roi=torch.tensor([0.2, 0.1, 0.7, 0.6]).repeat(frames, 2, 1),
                      starts=starts, ends=np.minimum(starts + length, frames),
                      instructions=[f"put the cube {i % 10} on the plate" for i in range(len(starts))],
                      task_ids=np.arange(len(starts)) % 10)


class Trainer:
    """One method's model, optimiser and sampler, stepped a few steps at a time between the others."""

    def __init__(self, pcfg: PolicyConfig, terms: Terms, foca: FocaConfig, batch: int):
        torch.manual_seed(0)
        self.model = VLA(pcfg)
        self.params = list(self.model.parameters())
        self.opt = make_optimizer(self.params, policy_optimisation(1, 3e-4))
        self.rng = np.random.default_rng(0)
        self.terms, self.foca, self.batch = terms, foca, batch
        self.future = foca if terms.foca else None

    def run(self, data: PolicyData, steps: int) -> tuple[float, float]:
        """(wall, CPU) seconds per step over `steps` steps."""
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(steps):
            b = sample_batch(data, self.batch, self.rng, self.model.cfg.chunk, self.future)
            gradient_step(policy_losses(self.model, b, self.terms, self.foca)["total"], self.params, self.opt)
        return (time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--steps", type=int, default=8, help="steps per method per round")
    ap.add_argument("--batch", type=int, default=0, help="default: policy.batch")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, _ = load_config({})
    batch = args.batch or cfg.policy.batch
    data = synthetic_data(channels=cfg.vision.channels)
    foca = FocaConfig.from_cfg(cfg)
    fm, imp_terms, foca_terms = Terms.parse("fm"), Terms.parse("fm+imp"), Terms.parse("fm+exp+imp")
    configs = {"baseline": (PolicyConfig.for_terms(cfg, fm), fm),
               "foca_imp": (PolicyConfig.for_terms(cfg, imp_terms), imp_terms),
               "foca": (PolicyConfig.for_terms(cfg, foca_terms), foca_terms),
               "foca_paper_ne8": (dataclasses.replace(PolicyConfig.for_terms(cfg, foca_terms), n_exp=8, exp_width=64),
                                  foca_terms)}
    trainers = {k: Trainer(p, t, foca, batch) for k, (p, t) in configs.items()}
    for t in trainers.values():
        t.run(data, 3)  # warm-up: allocator, kernels
    wall: dict[str, list[float]] = {k: [] for k in trainers}
    cpu: dict[str, list[float]] = {k: [] for k in trainers}
    for _ in range(args.rounds):
        for name, t in trainers.items():
            w, c = t.run(data, args.steps)
            wall[name].append(w)
            cpu[name].append(c)

    def ratio(times: dict[str, list[float]], name: str) -> float:
        return round(statistics.median(a / b for a, b in zip(times[name], times["baseline"], strict=True)), 3)

    med = {k: statistics.median(v) for k, v in wall.items()}
    report = {"batch": batch, "rounds": args.rounds, "steps_per_round": args.steps, "threads": args.threads,
              "median_step_seconds": {k: round(v, 4) for k, v in med.items()},
              "samples_per_second": {k: round(batch / v, 1) for k, v in med.items()},
              "f_tokens": {k: p.sequence_length for k, (p, _, _) in configs.items()},
              "n_exp": {k: p.n_exp for k, (p, _, _) in configs.items()},
              "over_baseline_wall": {k: ratio(wall, k) for k in trainers if k != "baseline"},
              "over_baseline_cpu": {k: ratio(cpu, k) for k in trainers if k != "baseline"},
              "gate": GATE}
    report["foca_meets_gate"] = report["over_baseline_wall"]["foca"] <= GATE
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
