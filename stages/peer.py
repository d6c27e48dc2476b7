"""Stage `peer`: LeRobot's ACT trained with `lerobot-train` on the regime's demos, evaluated like `evaluate`.

Training: the `demos` dataset restricted to the regime's episodes (`regimes.json`, the same nested subset our
policy stages load), offline, with a budget matched to the baseline in training samples:
peer.steps x peer.batch = policy.steps x policy.batch (0 = derived; see `matched_budget`).
Evaluation: the same trials as `evaluate` (demos' eval_seeds.json, first eval.n_seeds; per-task step limit
evaluate.horizon_factor x the longest expert demo, capped by sim.max_steps), the checkpoint loaded in-process
with LeRobot's own classes and stepped in lockstep; `metrics.json` has evaluate's schema, so `ablate` reads it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from dreamfoca.artifacts import Demos
from dreamfoca.atomic import write_json_atomic
from dreamfoca.eval.rollout import run_lockstep
from dreamfoca.eval.trials import TrialsConfig, plan_trials, write_evaluation
from dreamfoca.interop.lerobot_train import PeerSpec, matched_budget, parse_update_seconds, train
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.tasks import TARGET_TASKS

# speed and placement only (lerobot-train's dataloader workers, its device, checkpoint spacing): not hashed
RUNTIME = ("peer.num_workers", "peer.device", "policy.checkpoint_every")
PEER_KEYS = ("peer.steps", "peer.batch", *(k for k in PeerSpec.keys() if k not in RUNTIME))


def peer_spec(ctx: StageContext) -> PeerSpec:
    c, p = ctx.cfg, ctx.cfg.peer
    steps, batch = matched_budget(c.policy.steps, c.policy.batch, p.steps, p.batch)
    demos = Demos(ctx.inputs["demos"])
    # W&B: lerobot-train logs itself; TensorBoard: its logged lines are forwarded (train_peer)
    return PeerSpec.from_cfg(c, dataset_root=demos.dataset, output_dir=ctx.out_dir / "lerobot_train",
                             episodes=demos.regime(c.regime), steps=steps, batch=batch, seed=training_seed(c),
                             wandb_project=ctx.tracker.project if ctx.tracker.backend == "wandb" else "",
                             wandb_mode=ctx.tracker.wandb_mode)


def train_peer(ctx: StageContext, spec: PeerSpec) -> tuple[Path, dict]:
    """`pretrained_model/` in the stage dir (kept) and training stats; lerobot-train's checkpoints are dropped."""
    final = ctx.out_dir / "pretrained_model"
    stats_path = ctx.out_dir / "train_stats.json"
    if final.exists() and stats_path.exists():
        return final, json.loads(stats_path.read_text())
    log_path = ctx.out_dir / "train_log.txt"
    ctx.logger.info("peer: lerobot-train %s, %d steps x batch %d on %d episodes (log %s)", spec.policy,
                    spec.steps, spec.batch, len(spec.episodes), log_path)
    forward = ctx.tracker.writer("peer") if ctx.tracker.backend == "tensorboard" else None
    model_dir, timing = train(spec, log_path, track=forward)
    updates = [u + d for _, u, d in parse_update_seconds(log_path.read_text(errors="replace"))]
    updates = updates[1:] or updates  # the first interval holds the warm-up steps
    stats = {**timing, "steps": spec.steps, "batch": spec.batch, "samples": spec.steps * spec.batch,
             "episodes": len(spec.episodes),
             "samples_per_second_logged": round(spec.batch / float(np.mean(updates)), 2) if updates else None,
             "command": spec.args()}
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(model_dir, tmp)
    os.replace(tmp, final)
    write_json_atomic(stats_path, stats)
    shutil.rmtree(spec.output_dir / "checkpoints", ignore_errors=True)  # optimiser states: hundreds of MB each
    return final, stats


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    spec = peer_spec(ctx)
    policy_dir, train_stats = train_peer(ctx, spec)
    demos = Demos(ctx.inputs["demos"])
    plan = plan_trials(demos, demos, TARGET_TASKS, TrialsConfig.from_cfg(c))
    from dreamfoca.interop.lerobot_policy import LeRobotPlanner  # lerobot's policy stack: import when used

    planner = LeRobotPlanner(policy_dir, c.sim.image_size)
    ctx.logger.info("peer evaluate %s (%s) on %d tasks x %d seeds %s..%s", spec.policy, policy_dir,
                    len(plan.horizons), len(plan.seeds), plan.seeds[0], plan.seeds[-1])
    run_lockstep(lambda need, obs, texts: planner(obs, texts), plan.trials, plan.horizons, c.sim.image_size,
                 plan.record, envs_at_once=c.evaluate.envs, log=ctx.logger.info, desc="peer evaluate")
    extra = {"stage": "peer", "policy": spec.policy, "regime": c.regime, "init": "scratch (lerobot-train)",
             "losses": [f"lerobot:{spec.policy}"], "n_action_steps": planner.n_action_steps,
             **{k: v for k, v in train_stats.items() if k != "command"}}
    write_evaluation(ctx.out_dir, plan, f"peer LeRobot {spec.policy} (regime {c.regime}, {spec.steps}x{spec.batch})",
                     {"policy_stage": "peer", "policy_dir": str(policy_dir), "policy_extra": extra, "suite": "target"})


register(Rule(
    name="peer", run=run, needs=("demos",), version="1",
    doc="LeRobot ACT trained by lerobot-train on the regime's demos (budget matched in samples), evaluated "
        "on evaluate's held-out seeds and horizons",
    keys=("seed", "train_seed", "regime", "sim.image_size", *TrialsConfig.keys(), "policy.steps", "policy.batch",
          *PEER_KEYS),
    runtime_keys=("evaluate.envs", *RUNTIME),
    outputs=("pretrained_model", "metrics.json", "trials.csv", "success.png", "videos", "train_log.txt",
             "train_stats.json"),
))
