"""Policy stages: `pretrain_policy` (base VLA on play), `baseline`, `foca`, `phase1`, `phase2`.

Every adaptation stage starts from the base VLA (`policy.init=pretrained`, the default) or from random
init (`scratch`), and trains with the same loop, optimiser, schedule, batch and step count, so methods
differ only in their tokens and losses. FOCA's tokens and heads are new parameters added on top of the base.
"""

from __future__ import annotations

import torch

from dreamfoca.artifacts import Demos, IDMArtifact, PolicyArtifact, Pretrain, Suite, Synthetic
from dreamfoca.eval.replay import replay_summary
from dreamfoca.idm.label import LabellingError, dataset_videos, replay_log, synthetic_labeller
from dreamfoca.pipeline.config import ConfigError, training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.policy.configuration import FM, FocaConfig, LossSpecError, PolicyConfig, Terms
from dreamfoca.policy.model import VLA
from dreamfoca.policy.recipes import (
    OUTPUTS,
    PolicyInputs,
    adaptation_needs,
    base_policy,
    initial_model,
    set_state_stats,
    train_and_save,
)
from dreamfoca.vision.encoder import CheckpointError

# what every policy stage's hash covers: the architecture (PolicyConfig's keys), the batch and the adaptation lr
POLICY_KEYS = ("seed", *PolicyConfig.keys(), "policy.batch", "policy.lr")
FOCA_KEYS = FocaConfig.keys()
RUNTIME = ("policy.checkpoint_every",)


def _inputs(ctx: StageContext) -> tuple[Pretrain, PolicyInputs]:
    pre = Pretrain(ctx.inputs["pretrain"], ctx.device)
    return pre, PolicyInputs(pre.vision, pre.vision_hash, ctx.feature_cache)


def _train(ctx: StageContext, model: VLA, data, terms: Terms, steps: int, extra: dict, lr: float | None = None,
           seed: int | None = None, anchor: float | None = None) -> None:
    """lr / seed default to the adaptation ones (policy.lr, train_seed) that every compared method shares."""
    c = ctx.cfg
    train_and_save(ctx.out_dir, ctx.rule.name, model, data, terms, FocaConfig.from_cfg(c) if terms.foca else None,
                   steps, c.policy.lr if lr is None else lr, c.policy.batch,
                   training_seed(c) if seed is None else seed, c.policy.checkpoint_every, extra, ctx.logger,
                   ctx.tracker.writer("policy"), device=ctx.device, anchor=anchor)


def run_pretrain_policy(ctx: StageContext) -> None:
    c = ctx.cfg
    pre, inputs = _inputs(ctx)
    data = inputs.dataset(Suite(ctx.inputs["play"]).dataset)
    torch.manual_seed(c.seed)
    model = VLA(PolicyConfig.for_terms(c, FM))
    set_state_stats(model, data)
    _train(ctx, model, data, FM, c.policy.pretrain_steps,
           {"stage": "pretrain_policy", "init": "scratch", "vision_hash": pre.vision_hash},
           lr=c.policy.pretrain_lr, seed=c.seed)  # the base follows `seed`: every training seed shares it


def train_on_demos(ctx: StageContext, terms: Terms) -> None:
    """`baseline` (fm) and `foca` (fm + FOCA terms): the same body, so they differ only in tokens and losses."""
    c = ctx.cfg
    pre, inputs = _inputs(ctx)
    data = inputs.demos(Demos(ctx.inputs["demos"]), c.regime, terms)
    torch.manual_seed(training_seed(c))
    model = initial_model(PolicyConfig.for_terms(c, terms), base_policy(ctx.inputs, c.policy.init), data)
    _train(ctx, model, data, terms, c.policy.steps,
           {"stage": ctx.rule.name, "regime": c.regime, "init": c.policy.init, "vision_hash": pre.vision_hash})


def run_baseline(ctx: StageContext) -> None:
    train_on_demos(ctx, FM)


def run_foca(ctx: StageContext) -> None:
    train_on_demos(ctx, Terms.parse(ctx.cfg.foca.losses))


def run_phase1(ctx: StageContext) -> None:
    c = ctx.cfg
    terms = Terms.parse(c.phase1.losses)
    if "fm" in terms:
        raise LossSpecError(f"phase1.losses={c.phase1.losses!r}: synthetic videos have no actions; "
                            f"use imp or imp+exp")
    pre, inputs = _inputs(ctx)
    syn = Synthetic(ctx.inputs["synthesize"]).require_kept()
    picked, replayed = _replayed(ctx, pre, syn) if c.phase1.replay_filter else (None, {})
    data = inputs.videos(syn, terms, episodes=picked)
    # from scratch, proprio statistics come from the real demos phase 2 will train on (videos carry no state)
    stats_from = inputs.demos(Demos(ctx.inputs["demos"]), c.regime, FM) if c.policy.init == "scratch" else None
    torch.manual_seed(training_seed(c))
    model = initial_model(PolicyConfig.for_terms(c, terms), base_policy(ctx.inputs, c.policy.init), stats_from)
    anchor = c.phase1.anchor
    _train(ctx, model, data, terms, c.phase1.steps,
           {"stage": "phase1", "regime": c.regime, "init": c.policy.init, "vision_hash": pre.vision_hash,
            **({"anchor": anchor} if anchor else {}), **replayed}, anchor=anchor)


def _replayed(ctx: StageContext, pre: Pretrain, syn: Synthetic) -> tuple[list[int], dict]:
    """phase1.replay_filter: the kept videos whose IDM labels (igm.labels), replayed open loop from their source
    demo's initial state, achieve their instruction, and what the replays did."""
    c = ctx.cfg
    idm, _ = IDMArtifact(ctx.inputs["idm"]).load(pre.vision_hash)
    stride = c.worldmodel.stride
    videos = dataset_videos(syn.dataset, pre.vision, pre.vision_hash, ctx.feature_cache, None, 1)
    log = replay_log(videos, syn.replay_rows(Demos(ctx.inputs["demos"]).seeds),
                     synthetic_labeller(idm, stride, c.igm.labels, training_seed(c), syn))
    picked = [v.index for v in log if v.achieved]
    if not picked:
        raise LabellingError(f"none of the {len(log)} kept videos replays to its instruction, so "
                             "phase1.replay_filter=true leaves nothing to train on; set phase1.replay_filter=null")
    return picked, {"replay_filter": True, "labels": c.igm.labels, "labelled_videos": len(log),
                    "replayed_videos": len(picked),
                    "replay_consistency": replay_summary((v.instruction, v.replay) for v in log)}


def run_phase2(ctx: StageContext) -> None:
    c = ctx.cfg
    terms = Terms.parse(c.phase2.losses)
    pre, inputs = _inputs(ctx)
    phase1, extra = PolicyArtifact(ctx.inputs["phase1"]).load(pre.vision_hash)
    if terms - phase1.cfg.terms:
        raise CheckpointError(f"phase2.losses={c.phase2.losses!r} needs FOCA tokens the phase-1 policy lacks "
                              f"(it trained {extra.get('losses')}); add them to phase1.losses")
    data = inputs.demos(Demos(ctx.inputs["demos"]), c.regime, terms)
    frac = c.phase2.synthetic_fraction
    if frac > 0:  # co-training: the synthetic videos stay in every minibatch, under the FOCA terms only
        data = inputs.cotrain(data, inputs.videos(Synthetic(ctx.inputs["synthesize"]), terms), frac)
    torch.manual_seed(training_seed(c))
    _train(ctx, phase1.train(), data, terms, c.policy.steps,
           {"stage": "phase2", "regime": c.regime, "init": "phase1", "vision_hash": pre.vision_hash,
            "synthetic_fraction": frac})


register(Rule(
    name="pretrain_policy", run=run_pretrain_policy, needs=("pretrain", "play"), version="3",
    doc="the base VLA (no FOCA tokens) trained on play with the flow-matching loss",
    keys=(*POLICY_KEYS, "policy.pretrain_steps", "policy.pretrain_lr"),
    runtime_keys=RUNTIME,
    outputs=OUTPUTS))
register(Rule(
    name="baseline", run=run_baseline, needs=("pretrain", "demos", "pretrain_policy"), version="3",
    dynamic_needs=adaptation_needs("pretrain", "demos"),
    doc="the pi0-like baseline: flow matching only, on the regime's real demos",
    keys=(*POLICY_KEYS, "regime", "policy.steps", "policy.init", "train_seed"),
    runtime_keys=RUNTIME, outputs=OUTPUTS, distributed=True))
register(Rule(
    name="foca", run=run_foca, needs=("pretrain", "demos", "pretrain_policy"), version="4",
    dynamic_needs=adaptation_needs("pretrain", "demos"),
    doc="FOCA on real demos only (foca.losses: fm+imp | fm+exp | fm+exp+imp)",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "regime", "policy.steps", "policy.init", "foca.losses",
          "train_seed"),
    runtime_keys=RUNTIME, outputs=OUTPUTS, distributed=True))


def _check_phase1(cfg) -> None:
    """phase1.anchor pulls toward the base VLA, so it needs one (`policy.init=pretrained`)."""
    if cfg.phase1.anchor is not None and cfg.policy.init != "pretrained":
        raise ConfigError(f"phase1.anchor={cfg.phase1.anchor} pulls toward the base VLA's weights, but "
                          f"policy.init={cfg.policy.init} starts from random init; set phase1.anchor=null")


_PHASE1_NEEDS = adaptation_needs("pretrain", "synthesize", scratch_extra=("demos",))


def _phase1_needs(cfg) -> tuple[str, ...]:
    """The replay filter labels the videos with the regime's IDM and replays them from the demos' states."""
    return tuple(dict.fromkeys((*_PHASE1_NEEDS(cfg), *(("idm", "demos") if cfg.phase1.replay_filter else ()))))


register(Rule(
    name="phase1", run=run_phase1, needs=("pretrain", "synthesize", "pretrain_policy"), version="4",
    dynamic_needs=_phase1_needs,
    dynamic_keys=lambda cfg: ("igm.labels", "worldmodel.stride") if cfg.phase1.replay_filter else (),
    doc="FOCA phase 1: implicit (+ explicit) future losses on synthetic videos only, no action loss",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "regime", "phase1.steps", "phase1.losses", "phase1.anchor", "phase1.replay_filter",
          "policy.init", "train_seed"),
    runtime_keys=RUNTIME, outputs=OUTPUTS, distributed=True, check=_check_phase1))


def _phase2_needs(cfg) -> tuple[str, ...]:
    """Co-training (phase2.synthetic_fraction > 0) reads the synthetic videos again."""
    return ("pretrain", "demos", "phase1", *(("synthesize",) if cfg.phase2.synthetic_fraction > 0 else ()))


register(Rule(
    name="phase2", run=run_phase2, needs=("pretrain", "demos", "phase1"), dynamic_needs=_phase2_needs, version="4",
    doc="FOCA phase 2: from phase 1, train on the regime's real demos (phase2.losses); with "
        "phase2.synthetic_fraction > 0 the synthetic videos stay in every minibatch (co-training)",
    keys=(*POLICY_KEYS, *FOCA_KEYS, "regime", "policy.steps", "phase2.losses",
          "phase2.synthetic_fraction", "train_seed"),
    runtime_keys=RUNTIME, outputs=OUTPUTS, distributed=True))
