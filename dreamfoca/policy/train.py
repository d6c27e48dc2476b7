"""Policy training: the VLA's sampler and objective on the shared loop (`dreamfoca.training.fit`).

Every policy stage trains through `train_policy` with the same optimiser, schedule and seeding, so compared
methods differ only in their data, tokens and loss terms.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dreamfoca.distributed import world
from dreamfoca.policy.configuration import FocaConfig, Terms
from dreamfoca.policy.data import Mixture, PolicyData
from dreamfoca.policy.losses import PolicyObjective
from dreamfoca.policy.model import VLA
from dreamfoca.tracking import Track
from dreamfoca.training import Optimisation, fit


def policy_optimisation(steps: int, lr: float, checkpoint_every: int | None = None,
                        log_every: int = 100, anchor: float | None = None) -> Optimisation:
    """Every policy stage's update rule: fused AdamW, 5 % linear warm-up then cosine decay, gradient norm 1; `anchor`
    pulls the base VLA's parameters back toward their starting values (`Optimisation.pull`)."""
    return Optimisation(steps=steps, lr=lr, schedule="warmup_cosine", warmup=0.05, clip=1.0, fused=True,
                        checkpoint_every=checkpoint_every, log_every=log_every, pull=anchor)


def train_policy(model: VLA, data: PolicyData | Mixture, opt: Optimisation, batch: int, seed: int,
                 terms: Terms, foca: FocaConfig | None, state_path: Path | None,
                 log: Callable[[str], None] = print, desc: str = "policy",
                 track: Track | None = None, device: str = "cpu") -> dict[str, list[float]]:
    """Train every parameter of `model` in place; returns per-step loss curves (per term and `total`). Each rank
    seeds its own minibatch stream from (seed, rank). `foca` (weights, future sampling) goes with a FOCA term.
    With `opt.pull`, every parameter but FOCA's new tokens and heads is pulled toward its value now."""
    rank, _ = world()
    torch.manual_seed(seed * 1000 + rank)
    rng = np.random.default_rng([seed, rank])
    chunk, terms = model.cfg.chunk, Terms(terms)
    future = foca if terms.foca else None
    new = set(model.foca_parameter_names())
    anchored = [p for n, p in model.named_parameters() if n not in new and p.requires_grad]
    return fit(model, PolicyObjective(model, terms, foca), lambda r: data.sample(batch, r, chunk, future), opt,
               rng, state_path=state_path, desc=desc, log=log, track=track, distributed=True,
               hint="lower the learning rate (policy.lr)", device=device, anchored=anchored)
