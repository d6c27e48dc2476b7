"""The one training loop: every trainer (policy, IDM, V, video model) brings a sampler and a loss, nothing else.

`fit` owns the optimiser (AdamW), the learning-rate schedule, gradient clipping, the non-finite-loss stop,
progress (tqdm, log lines, an experiment tracker), checkpoint / resume and DistributedDataParallel:

- Resumable: with a `state_path`, every `checkpoint_every` steps (and, in a single process, whenever
  `checkpoint_seconds` have passed since the last one) the model, optimiser, schedule, step, loss
  history and both RNG states go there atomically; a rerun continues from it and ends with the same
  parameters as an uninterrupted run.
- A non-finite loss stops training with an error naming the step; the last good state is kept.
- Under `torchrun` (WORLD_SIZE > 1, `distributed=True`) the objective is wrapped in DistributedDataParallel;
  each rank draws its own minibatches, gradients are averaged, and only rank 0 writes or logs.
- On a `device` (`dreamfoca.devices`): the model and each minibatch move there for training, and the model comes
  back on the CPU. Every random draw stays on the CPU generators, so the checkpointed RNG states are the whole
  story on any device.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from dreamfoca.atomic import atomic_path
from dreamfoca.devices import resolve, to_device
from dreamfoca.distributed import world
from dreamfoca.errors import UserFacingError
from dreamfoca.tracking import Track

# objective(batch) -> (loss to minimise, named values to log; the loss itself included)
Objective = Callable[[Any], tuple[torch.Tensor, dict[str, torch.Tensor]]]
SCHEDULES = ("warmup_cosine", "one_cycle")
PRECISIONS = {"bf16": torch.bfloat16}  # the dtypes `Optimisation.autocast` names
RESUME_EVERY = 500  # steps between the resume states of V, the video model and the IDM (a kill loses fewer)
RESUME_SECONDS = 120.0  # and at most this much training lost to a kill, whatever a step costs


class TrainingDiverged(UserFacingError, RuntimeError):
    """The loss became NaN/inf; the message names the step, the kept checkpoint and what to change."""


@dataclass(frozen=True)
class Optimisation:
    """How a trainer updates its parameters. Every trainer sets these explicitly from its config section.

    steps: gradient steps. lr: peak learning rate. schedule: `warmup_cosine` (linear warm-up over `warmup` of the
    steps, then cosine decay to 0) or `one_cycle` (torch's OneCycleLR, its warm-up over `warmup` of the steps, with
    momentum cycling). clip: max global gradient norm (None: no clipping). fused: AdamW's fused kernel (the same
    update rule, one kernel per step). weight_decay: AdamW's decoupled decay. checkpoint_every: steps between
    resume states (with a state path; None: only at the end). checkpoint_seconds: also write one when this many
    seconds of training have passed since the last (single process only: under DDP every rank must agree when;
    None: by steps alone). log_every: steps between log lines. autocast: None (float32) or `bf16`: the objective
    runs under bfloat16 autocast (convolutions and matrix products in bfloat16, faster for the video model on CPUs
    with AVX-512 BF16, far slower on CPUs without: `native_bf16`, `bench/video_train_speed.py`), while the
    parameters, their gradients and the optimiser state stay float32. pull: None, or a decoupled pull of `fit`'s
    anchored parameters toward their values when training began (L2-SP with AdamW's decoupling): after every
    update each moves lr_t · pull of the way back, so a parameter the loss pushes at a steady Adam step of lr_t
    settles about 1 / pull from where it started."""

    steps: int
    lr: float
    schedule: str
    warmup: float
    clip: float | None
    fused: bool
    weight_decay: float = 1e-4
    checkpoint_every: int | None = None
    checkpoint_seconds: float | None = RESUME_SECONDS
    log_every: int = 100
    autocast: str | None = None
    pull: float | None = None

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule {self.schedule!r} is not one of {SCHEDULES}")
        if self.autocast is not None and self.autocast not in PRECISIONS:
            raise ValueError(f"autocast {self.autocast!r} is not one of {sorted(PRECISIONS)} or null (float32)")
        if self.pull is not None and self.pull <= 0:
            raise ValueError(f"pull {self.pull!r} must be positive, or None for none")


def warmup_cosine(steps: int, warmup: float) -> Callable[[int], float]:
    """The learning-rate multiplier of step `step`: linear warm-up, then cosine decay."""
    warm = max(1, int(warmup * steps))

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = (step - warm) / max(1, steps - warm)
        return 0.5 * (1 + np.cos(np.pi * min(1.0, progress)))
    return f


def native_bf16(device: torch.device) -> bool:
    """Whether `device` computes in bfloat16 natively: a GPU that supports it, a CPU with AVX-512 BF16 or AMX. On
    other CPUs torch emulates bfloat16 convolutions and products, far slower than float32
    (`bench/video_train_speed.py`)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return True


def autocast(name: str | None, device_type: str) -> torch.autocast:
    """The autocast context of `Optimisation.autocast` `name` on `device_type`; None: disabled (float32)."""
    cast = PRECISIONS.get(name)
    return torch.autocast(device_type, dtype=cast or torch.float32, enabled=cast is not None)


def make_optimizer(params: list[nn.Parameter], opt: Optimisation) -> torch.optim.AdamW:
    """AdamW; fused where asked and every parameter is a float tensor on the CPU or a GPU."""
    fused = opt.fused and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    return torch.optim.AdamW(params, lr=opt.lr, weight_decay=opt.weight_decay, **({"fused": True} if fused else {}))


def make_schedule(optimizer: torch.optim.Optimizer, opt: Optimisation) -> torch.optim.lr_scheduler.LRScheduler:
    if opt.schedule == "one_cycle":
        return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=opt.lr, total_steps=max(opt.steps, 1),
                                                   pct_start=opt.warmup)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(opt.steps, opt.warmup))


class Anchor:
    """Parameters and a copy of their values now, to pull them back toward (`Optimisation.pull`)."""

    def __init__(self, params: list[nn.Parameter], strength: float):
        self.params, self.strength = params, strength
        self.start = [p.detach().clone() for p in params]

    @torch.no_grad()
    def pull(self, lr: float) -> None:
        """θ ← θ + min(1, lr · strength) · (θ_start − θ)."""
        if self.params:
            torch._foreach_lerp_(self.params, self.start, min(1.0, lr * self.strength))


def gradient_step(loss: torch.Tensor, params: list[nn.Parameter], optimizer: torch.optim.Optimizer,
                  clip: float | None = 1.0) -> None:
    """Backward, clip the global gradient norm, update."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip is not None:
        torch.nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()


def _save_atomic(obj: dict, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def fit(model: nn.Module, objective: Objective, sample: Callable[[np.random.Generator], Any], opt: Optimisation,
        rng: np.random.Generator, params: list[nn.Parameter] | None = None, state_path: Path | None = None,
        desc: str = "train", log: Callable[[str], None] | None = None, track: Track | None = None,
        hint: str = "lower the learning rate", distributed: bool = False,
        device: str | torch.device | None = "cpu", anchored: list[nn.Parameter] | None = None
        ) -> dict[str, list[float]]:
    """Train `params` (default: every trainable parameter of `model`) in place for `opt.steps` steps of
    `objective(sample(rng))` on `device`; returns each logged value per step. The caller seeds torch and builds
    `rng`, so a trainer keeps its own seeding; resume restores both. `hint` ends the divergence error (what to
    change). With `opt.pull`, `anchored` (default: `params`) are pulled toward their values at this call, taken
    before any resume state loads, so a resumed run pulls toward the same start."""
    rank, size = world()
    device = resolve(device)
    model.to(device)  # in place: `params` stay the same Parameter objects
    params = [p for p in model.parameters() if p.requires_grad] if params is None else params
    optimizer = make_optimizer(params, opt)
    sched = make_schedule(optimizer, opt)
    anchor = Anchor(params if anchored is None else anchored, opt.pull) if opt.pull else None
    history: dict[str, list[float]] = {}
    start_step = 0
    if state_path is not None and state_path.exists():
        blob = torch.load(state_path, map_location="cpu", weights_only=False)
        model.load_state_dict(blob["model"])
        optimizer.load_state_dict(blob["optimizer"])
        sched.load_state_dict(blob["scheduler"])
        torch.set_rng_state(blob["torch_rng"][rank])
        rng.bit_generator.state = blob["numpy_rng"][rank]
        history, start_step = blob["history"], blob["step"]
        _log(log, rank, f"{desc}: resumed from {state_path} at step {start_step}")
    net: Callable = objective
    if distributed and size > 1:  # DDP must see the forward that computes the losses, so its gradient hooks fire
        net = nn.parallel.DistributedDataParallel(objective, find_unused_parameters=True)
    if opt.autocast == "bf16" and not native_bf16(device):
        _log(log, rank, f"{desc}: warning: bfloat16 autocast on a {device.type} without native bfloat16 (AVX-512 BF16 "
                        f"or AMX): torch emulates it, much slower than float32; train in float32 here "
                        f"(worldmodel.precision=null) unless this run must reproduce a bf16 one")
    model.train()
    started = saved = time.time()
    by_time = opt.checkpoint_seconds is not None and size == 1
    bar = tqdm(range(start_step, opt.steps), desc=desc, initial=start_step, total=opt.steps, disable=rank != 0)
    for step in bar:
        with autocast(opt.autocast, device.type):
            loss, values = net(to_device(sample(rng), device))
        if not torch.isfinite(loss):
            kept = f"the last good state is {state_path} (step {_steps(history)})" if state_path and \
                state_path.exists() else "no checkpoint was written yet"
            raise TrainingDiverged(f"{desc}: loss became {loss.item()} at step {step}; {kept}. "
                                   f"{hint[:1].upper() + hint[1:]} or check the dataset for NaN values")
        gradient_step(loss, params, optimizer, opt.clip)
        if anchor is not None:
            anchor.pull(sched.get_last_lr()[0])
        sched.step()
        for k, v in values.items():
            history.setdefault(k, []).append(float(v.detach()))
        done = step + 1
        if track is not None and rank == 0:
            track(step, {k: v[-1] for k, v in history.items()} | {"lr": sched.get_last_lr()[0]})
        if rank == 0 and (step % opt.log_every == 0 or done == opt.steps):
            recent = ", ".join(f"{k} {np.mean(v[-50:]):.4f}" for k, v in history.items())
            bar.set_postfix_str(recent, refresh=False)
            _log(log, rank, f"{desc} step {step} {recent} ({time.time() - started:.0f}s)")
        if state_path is not None and ((opt.checkpoint_every and done % opt.checkpoint_every == 0)
                                       or (by_time and time.time() - saved >= opt.checkpoint_seconds)
                                       or done == opt.steps):
            _checkpoint(model, optimizer, sched, rng, history, done, state_path, rank, size)
            saved = time.time()
    model.eval()
    model.to("cpu")
    return history


def _log(log: Callable[[str], None] | None, rank: int, message: str) -> None:
    if log is not None and rank == 0:
        log(message)


def _steps(history: dict[str, list[float]]) -> int:
    return len(next(iter(history.values()))) if history else 0


def _checkpoint(model, optimizer, sched, rng, history, step, path: Path, rank: int, size: int) -> None:
    torch_states = [torch.get_rng_state()]
    numpy_states = [rng.bit_generator.state]
    if size > 1:
        torch_states = [None] * size
        numpy_states = [None] * size
        torch.distributed.all_gather_object(torch_states, torch.get_rng_state())
        torch.distributed.all_gather_object(numpy_states, rng.bit_generator.state)
    if rank == 0:
        _save_atomic({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                      "scheduler": sched.state_dict(), "torch_rng": torch_states, "numpy_rng": numpy_states,
                      "history": history, "step": step}, path)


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
