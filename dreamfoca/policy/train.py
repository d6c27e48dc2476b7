"""The one training loop every policy stage shares (same optimiser, schedule and seeding: a fair comparison).

- Resumable: every `checkpoint_every` steps the model, optimiser, schedule, step and both RNG states go to
  `train_state.pt` atomically; a rerun of an interrupted stage continues from there and ends with the same
  parameters as an uninterrupted run.
- A non-finite loss stops training with an error naming the step; the last good `train_state.pt` is kept.
- Under `torchrun` (WORLD_SIZE > 1) the model is wrapped in DistributedDataParallel; each rank draws its own
  minibatches, gradients are averaged, and only rank 0 writes files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from dreamfoca.atomic import atomic_path
from dreamfoca.distributed import world
from dreamfoca.errors import UserFacingError
from dreamfoca.policy.data import FutureSpec, Mixture, PolicyData
from dreamfoca.policy.losses import LossWeights, PolicyObjective
from dreamfoca.policy.model import VLA
from dreamfoca.tracking import Track


class TrainingDiverged(UserFacingError, RuntimeError):
    """The loss became NaN/inf; the message names the step, the kept checkpoint and what to change."""


@dataclass(frozen=True)
class TrainSpec:
    steps: int
    batch: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: float = 0.05       # fraction of steps of linear warm-up before cosine decay
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 100


def _save_atomic(obj: dict, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def make_optimizer(params: list[nn.Parameter], spec: TrainSpec) -> torch.optim.AdamW:
    """AdamW with the fused kernel where every parameter lives on the CPU or a GPU: the same update rule, one
    kernel instead of ~10 small ops per tensor, which was 4 % of a quick-profile policy step on 2 cores."""
    fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    return torch.optim.AdamW(params, lr=spec.lr, weight_decay=spec.weight_decay, fused=fused)


def gradient_step(loss: torch.Tensor, params: list[nn.Parameter], opt: torch.optim.Optimizer) -> None:
    """Backward, clip the global gradient norm to 1, update: the step every policy stage (and the bench) takes."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()


def lr_lambda(spec: TrainSpec) -> Callable[[int], float]:
    warm = max(1, int(spec.warmup * spec.steps))

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = (step - warm) / max(1, spec.steps - warm)
        return 0.5 * (1 + np.cos(np.pi * min(1.0, progress)))
    return f


def train_policy(model: VLA, data: PolicyData | Mixture, spec: TrainSpec, terms: frozenset[str], weights: LossWeights,
                 future: FutureSpec | None, state_path: Path | None, log: Callable[[str], None] = print,
                 desc: str = "policy", track: Track | None = None) -> dict[str, list[float]]:
    """Train every parameter of `model` in place; returns per-step loss curves (per term). `track` receives
    every step's losses and learning rate (an experiment logger, see `dreamfoca.tracking`)."""
    rank, size = world()
    params = list(model.parameters())
    opt = make_optimizer(params, spec)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(spec))
    torch.manual_seed(spec.seed * 1000 + rank)
    rng = np.random.default_rng([spec.seed, rank])
    history: dict[str, list[float]] = {}
    start_step = 0
    if state_path is not None and state_path.exists():
        blob = torch.load(state_path, map_location="cpu", weights_only=False)
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optimizer"])
        sched.load_state_dict(blob["scheduler"])
        torch.set_rng_state(blob["torch_rng"][rank])
        rng.bit_generator.state = blob["numpy_rng"][rank]
        history, start_step = blob["history"], blob["step"]
        log(f"{desc}: resumed from {state_path} at step {start_step}")
    net: nn.Module = PolicyObjective(model, terms, weights)
    if size > 1:  # DDP must see the forward that computes the losses, so its gradient hooks fire
        net = nn.parallel.DistributedDataParallel(net, find_unused_parameters=True)
    model.train()
    started = time.time()
    bar = tqdm(range(start_step, spec.steps), desc=desc, initial=start_step, total=spec.steps, disable=rank != 0)
    for step in bar:
        batch = data.sample(spec.batch, rng, model.cfg.chunk, future)
        losses = net(batch)
        if not torch.isfinite(losses["total"]):
            kept = f"the last good state is {state_path} (step {history_len(history)})" if state_path and \
                state_path.exists() else "no checkpoint was written yet"
            raise TrainingDiverged(f"{desc}: loss became {losses['total'].item()} at step {step}; {kept}. "
                                   f"Lower the learning rate (policy.lr) or check the dataset for NaN values")
        gradient_step(losses["total"], params, opt)
        sched.step()
        for k, v in losses.items():
            history.setdefault(k, []).append(float(v.detach()))
        done = step + 1
        if track is not None and rank == 0:
            track(step, {k: v[-1] for k, v in history.items()} | {"lr": sched.get_last_lr()[0]})
        if rank == 0 and (step % spec.log_every == 0 or done == spec.steps):
            recent = ", ".join(f"{k} {np.mean(v[-50:]):.4f}" for k, v in history.items())
            bar.set_postfix_str(recent, refresh=False)
            log(f"{desc} step {step} {recent} ({time.time() - started:.0f}s)")
        if state_path is not None and (done % spec.checkpoint_every == 0 or done == spec.steps):
            _checkpoint(model, opt, sched, rng, history, done, state_path, rank, size)
    model.eval()
    return history


def history_len(history: dict[str, list[float]]) -> int:
    return len(next(iter(history.values()))) if history else 0


def _checkpoint(model, opt, sched, rng, history, step, path: Path, rank: int, size: int) -> None:
    torch_states = [torch.get_rng_state()]
    numpy_states = [rng.bit_generator.state]
    if size > 1:
        torch_states = [None] * size
        numpy_states = [None] * size
        torch.distributed.all_gather_object(torch_states, torch.get_rng_state())
        torch.distributed.all_gather_object(numpy_states, rng.bit_generator.state)
    if rank == 0:
        _save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                      "torch_rng": torch_states, "numpy_rng": numpy_states, "history": history, "step": step},
                     path)


def parameter_sync_error(model: nn.Module) -> float:
    """Max |θ_rank − θ_rank0| over all parameters across the process group (0.0 when in sync or alone)."""
    _, size = world()
    if size == 1:
        return 0.0
    flat = torch.cat([p.detach().flatten() for p in model.parameters()])
    ref = flat.clone()
    torch.distributed.broadcast(ref, src=0)
    err = (flat - ref).abs().max()
    torch.distributed.all_reduce(err, op=torch.distributed.ReduceOp.MAX)
    return float(err)
