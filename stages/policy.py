"""Policy stages: `pretrain_policy` (base VLA on play), `baseline`, `foca`, `phase1`, `phase2`.

Every adaptation stage starts from the base VLA (`policy.init=pretrained`, the default) or from random
init (`scratch`), and trains with the same loop, optimiser, schedule, batch and step count, so methods
differ only in their tokens and losses. FOCA's tokens and heads are new parameters added on top of the base.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from dreamfoca.data.lerobot_io import DatasetError
from dreamfoca.distributed import world
from dreamfoca.eval.plots import loss_curves
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic
from dreamfoca.policy.checkpoint import adapt_from, load_policy, save_policy
from dreamfoca.policy.data import FutureSpec, Mixture, PolicyData, load_policy_data
from dreamfoca.policy.losses import LossSpecError, LossWeights, parse_losses
from dreamfoca.policy.model import VLA, PolicyConfig
from dreamfoca.policy.train import TrainSpec, parameter_sync_error, train_policy
from dreamfoca.vision.encoder import CheckpointError, FrozenVision, load_vision

POLICY_KEYS = ("seed", "policy.hidden", "policy.heads", "policy.layers", "policy.expert_layers", "policy.chunk",
               "policy.batch", "policy.lr")
FOCA_KEYS = ("foca.n_exp", "foca.exp_width", "foca.exp_init", "foca.exp_weight", "foca.imp_weight", "foca.temperature",
             "foca.gamma", "foca.k_max", "foca.future_frames", "foca.roi_grid")
OUTPUTS = ("policy.pt", "metrics.json", "loss.png")


def load_v(pretrain_dir: Path) -> tuple[FrozenVision, str]:
    vision = load_vision(pretrain_dir / "vision.pt")
    return vision, json.loads((pretrain_dir / "metrics.json").read_text())["vision_hash"]


def feature_cache(ctx: StageContext) -> Path:
    return ctx.out_dir.parents[1] / "_cache" / "features"


def policy_config(c, terms: frozenset[str] = frozenset()) -> PolicyConfig:
    p = c.policy
    foca = {}
    if terms & {"exp", "imp"}:
        f = c.foca
        foca = dict(n_exp=f.n_exp if "exp" in terms else 0, implicit="imp" in terms, exp_init=f.exp_init,
                    exp_width=f.exp_width, roi_grid=f.roi_grid)
    return PolicyConfig(channels=c.vision.channels, hidden=p.hidden, heads=p.heads, layers=p.layers,
                        expert_layers=p.expert_layers, chunk=p.chunk, **foca)


def future_spec(c) -> FutureSpec:
    return FutureSpec(gamma=c.foca.gamma, k_max=c.foca.k_max, frames=c.foca.future_frames)


def loss_weights(c) -> LossWeights:
    return LossWeights(exp=c.foca.exp_weight, imp=c.foca.imp_weight, temperature=c.foca.temperature)


def set_state_stats(model: torch.nn.Module, data: PolicyData) -> None:
    """Proprio normalisation (`state_mean` / `state_std` buffers) from the training data; a base VLA's stats
    travel with its checkpoint."""
    model.state_mean.copy_(data.state.mean(0))
    model.state_std.copy_(data.state.std(0).clamp_min(1e-3))


def initial_model(ctx: StageContext, cfg: PolicyConfig, data: PolicyData | None) -> VLA:
    if ctx.cfg.policy.init == "pretrained":
        model, _ = adapt_from(ctx.inputs["pretrain_policy"] / "policy.pt", cfg)
        return model
    model = VLA(cfg)
    if data is None or data.state is None:
        raise CheckpointError("policy.init=scratch needs action-labelled data for its state statistics")
    set_state_stats(model, data)
    return model


def regime_episodes(demos_dir: Path, regime: int) -> list[int]:
    return json.loads((demos_dir / "regimes.json").read_text())["regimes"][str(regime)]


def train_and_save(ctx: StageContext, model: VLA, data: PolicyData, terms: frozenset[str], steps: int,
                   extra: dict, lr: float | None = None, seed: int | None = None) -> None:
    """The shared tail of every policy stage: train (resumable), then policy.pt, loss.png, metrics.json.

    lr / seed default to the adaptation ones (policy.lr, train_seed) that every compared method shares."""
    c = ctx.cfg
    rank, size = world()
    lr = c.policy.lr if lr is None else lr
    seed = training_seed(c) if seed is None else seed
    spec = TrainSpec(steps=steps, batch=c.policy.batch, lr=lr, seed=seed,
                     checkpoint_every=c.policy.checkpoint_every)
    foca_on = bool(terms & {"exp", "imp"})
    future = future_spec(c) if foca_on else None
    weights = loss_weights(c) if foca_on else LossWeights()
    state_path = ctx.out_dir / "train_state.pt"
    total = sum(p.numel() for p in model.parameters())
    start = time.time()
    history = train_policy(model, data, spec, terms, weights, future, state_path, log=ctx.logger.info,
                           desc=f"{ctx.rule.name} ({'+'.join(sorted(terms))})", track=ctx.tracker.writer("policy"))
    seconds = time.time() - start
    sync = parameter_sync_error(model)
    if rank != 0:
        return
    model_hash = save_policy(ctx.out_dir / "policy.pt", model, extra={**extra, "losses": sorted(terms)})
    loss_curves(history, ctx.out_dir / "loss.png", f"{ctx.rule.name}: {'+'.join(sorted(terms))}")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        **extra, "losses": sorted(terms), "steps": steps, "batch": spec.batch, "train_seconds": round(seconds, 1),
        "samples_per_second": round(steps * spec.batch * size / max(seconds, 1e-9), 1),
        "final_loss": {k: float(np.mean(v[-50:])) for k, v in history.items()},
        "parameters": total, "foca_parameters": sum(p.numel() for n, p in model.named_parameters()
                                                    if n in set(model.foca_parameter_names())),
        "train_frames": data.frames, "train_episodes": data.episodes, "model_hash": model_hash,
        "world_size": size, "ddp_param_max_abs_diff": sync,
    })
    state_path.unlink(missing_ok=True)  # the finished policy supersedes the resume state


def demo_data(ctx: StageContext, vision, vision_hash, terms: frozenset[str]) -> PolicyData:
    demos = ctx.inputs["demos"]
    return load_policy_data(demos / "dataset", vision, vision_hash, feature_cache(ctx),
                            episodes=regime_episodes(demos, ctx.cfg.regime), need_actions=True,
                            need_roi="exp" in terms)


def synthetic_data(ctx: StageContext, vision, vision_hash, need_roi: bool) -> PolicyData:
    """The synthesize stage's kept videos (no actions, no state), or a clear error when it kept none."""
    syn = ctx.inputs["synthesize"]
    stats = json.loads((syn / "synth_stats.json").read_text())
    if stats["kept"] == 0:
        raise DatasetError(f"the synthetic dataset in {syn} is empty: the critic kept 0 of {stats['rollouts']} "
                           f"rollouts; lower critic.threshold or improve the video model")
    return load_policy_data(syn / "dataset", vision, vision_hash, feature_cache(ctx), need_actions=False,
                            need_roi=need_roi)


# ---------------------------------------------------------------------------------------------- stages
def run_pretrain_policy(ctx: StageContext) -> None:
    c = ctx.cfg
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    data = load_policy_data(ctx.inputs["play"] / "dataset", vision, vision_hash, feature_cache(ctx))
    torch.manual_seed(c.seed)
    model = VLA(policy_config(c))
    set_state_stats(model, data)
    train_and_save(ctx, model, data, frozenset({"fm"}), c.policy.pretrain_steps,
                   {"stage": "pretrain_policy", "init": "scratch", "vision_hash": vision_hash},
                   lr=c.policy.pretrain_lr, seed=c.seed)  # the base follows `seed`: every training seed shares it


def train_on_demos(ctx: StageContext, terms: frozenset[str]) -> None:
    """`baseline` (fm) and `foca` (fm + FOCA terms): the same body, so they differ only in tokens and losses."""
    c = ctx.cfg
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    data = demo_data(ctx, vision, vision_hash, terms)
    torch.manual_seed(training_seed(c))
    model = initial_model(ctx, policy_config(c, terms), data)
    train_and_save(ctx, model, data, terms, c.policy.steps,
                   {"stage": ctx.rule.name, "regime": c.regime, "init": c.policy.init, "vision_hash": vision_hash})


def run_baseline(ctx: StageContext) -> None:
    train_on_demos(ctx, frozenset({"fm"}))


def run_foca(ctx: StageContext) -> None:
    train_on_demos(ctx, parse_losses(ctx.cfg.foca.losses))


def run_phase1(ctx: StageContext) -> None:
    c = ctx.cfg
    terms = parse_losses(c.phase1.losses)
    if "fm" in terms:
        raise LossSpecError(f"phase1.losses={c.phase1.losses!r}: synthetic videos have no actions; "
                            f"use imp or imp+exp")
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    data = synthetic_data(ctx, vision, vision_hash, need_roi="exp" in terms)
    # from scratch, proprio statistics come from the real demos phase 2 will train on (videos carry no state)
    stats_from = demo_data(ctx, vision, vision_hash, frozenset({"fm"})) if c.policy.init == "scratch" else None
    torch.manual_seed(training_seed(c))
    model = initial_model(ctx, policy_config(c, terms), stats_from)
    train_and_save(ctx, model, data, terms, c.phase1.steps,
                   {"stage": "phase1", "regime": c.regime, "init": c.policy.init, "vision_hash": vision_hash})


def run_phase2(ctx: StageContext) -> None:
    c = ctx.cfg
    terms = parse_losses(c.phase2.losses)
    phase1, extra = load_policy(ctx.inputs["phase1"] / "policy.pt")
    has = {name for name, present in (("exp", phase1.cfg.n_exp > 0), ("imp", phase1.cfg.implicit)) if present}
    if terms - {"fm"} - has:
        raise CheckpointError(f"phase2.losses={c.phase2.losses!r} needs FOCA tokens the phase-1 policy lacks "
                              f"(it trained {extra.get('losses')}); add them to phase1.losses")
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    data = demo_data(ctx, vision, vision_hash, terms)
    frac = c.phase2.synthetic_fraction
    if frac > 0:  # co-training: the synthetic videos stay in every minibatch, under the FOCA terms only
        videos = synthetic_data(ctx, vision, vision_hash, need_roi="exp" in terms)
        data = Mixture([data, videos], [1.0 - frac, frac])
    torch.manual_seed(training_seed(c))
    train_and_save(ctx, phase1.train(), data, terms, c.policy.steps,
                   {"stage": "phase2", "regime": c.regime, "init": "phase1", "vision_hash": vision_hash,
                    "synthetic_fraction": frac})


def adaptation_needs(*base: str, scratch_extra: tuple[str, ...] = ()):
    """The base VLA when adapting from it; from scratch, whatever else the stage then needs instead."""
    def needs(cfg) -> tuple[str, ...]:
        return (*base, "pretrain_policy") if cfg.policy.init == "pretrained" else (*base, *scratch_extra)
    return needs


register(Rule(
    name="pretrain_policy", run=run_pretrain_policy, needs=("pretrain", "play"), version="3",
    doc="the base VLA (no FOCA tokens) trained on play with the flow-matching loss",
    keys=(*POLICY_KEYS, "vision.channels", "policy.pretrain_steps", "policy.pretrain_lr"),
    runtime_keys=("policy.checkpoint_every",),
    outputs=OUTPUTS))
register(Rule(
    name="baseline", run=run_baseline, needs=("pretrain", "demos", "pretrain_policy"), version="3",
    dynamic_needs=adaptation_needs("pretrain", "demos"),
    doc="the pi0-like baseline: flow matching only, on the regime's real demos",
    keys=(*POLICY_KEYS, "vision.channels", "regime", "policy.steps", "policy.init", "train_seed"),
    runtime_keys=("policy.checkpoint_every",), outputs=OUTPUTS, distributed=True))
register(Rule(
    name="foca", run=run_foca, needs=("pretrain", "demos", "pretrain_policy"), version="4",
    dynamic_needs=adaptation_needs("pretrain", "demos"),
    doc="FOCA on real demos only (foca.losses: fm+imp | fm+exp | fm+exp+imp)",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "vision.channels", "regime", "policy.steps", "policy.init", "foca.losses",
          "train_seed"),
    runtime_keys=("policy.checkpoint_every",), outputs=OUTPUTS, distributed=True))
register(Rule(
    name="phase1", run=run_phase1, needs=("pretrain", "synthesize", "pretrain_policy"), version="4",
    dynamic_needs=adaptation_needs("pretrain", "synthesize", scratch_extra=("demos",)),
    doc="FOCA phase 1: implicit (+ explicit) future losses on synthetic videos only, no action loss",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "vision.channels", "regime", "phase1.steps", "phase1.losses", "policy.init",
          "train_seed"),
    runtime_keys=("policy.checkpoint_every",), outputs=OUTPUTS, distributed=True))
def _phase2_needs(cfg) -> tuple[str, ...]:
    """Co-training (phase2.synthetic_fraction > 0) reads the synthetic videos again."""
    return ("pretrain", "demos", "phase1", *(("synthesize",) if cfg.phase2.synthetic_fraction > 0 else ()))


register(Rule(
    name="phase2", run=run_phase2, needs=("pretrain", "demos", "phase1"), dynamic_needs=_phase2_needs, version="4",
    doc="FOCA phase 2: from phase 1, train on the regime's real demos (phase2.losses); with "
        "phase2.synthetic_fraction > 0 the synthetic videos stay in every minibatch (co-training)",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "vision.channels", "regime", "policy.steps", "phase2.losses",
          "phase2.synthetic_fraction", "train_seed"),
    runtime_keys=("policy.checkpoint_every",), outputs=OUTPUTS, distributed=True))
