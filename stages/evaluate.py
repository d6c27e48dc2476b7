"""Stage `evaluate policy=<stage>`: closed-loop success on held-out initial states, Wilson 95% intervals.

Initial states come from `demos`' eval seed list (a range disjoint from every demo and play seed). Each
task's step limit is `evaluate.horizon_factor` x the longest expert demo of that task (capped by
sim.max_steps), so a policy gets time to recover but failures do not run for minutes.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dreamfoca.atomic import write_text_atomic
from dreamfoca.data.preview import write_preview_mp4
from dreamfoca.eval.plots import success_bars
from dreamfoca.eval.rollout import Trial, run_trials
from dreamfoca.eval.stats import wilson_interval
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic
from dreamfoca.policy.checkpoint import load_policy
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.tasks import EXPLORE_TASK, PLAY_TASKS, TARGET_TASKS
from dreamfoca.vision.encoder import CheckpointError
from dreamfoca.worldmodel.data import read_rows
from stages.policy import load_v


def task_horizons(rows: list[dict], factor: float, cap: int) -> dict[str, int]:
    longest: dict[str, int] = {}
    for r in rows:
        longest[r["task_name"]] = max(longest.get(r["task_name"], 0), int(r["length"]))
    return {t: min(cap, max(1, math.ceil(factor * n))) for t, n in longest.items()}


def summarise(trials: list[Trial]) -> dict:
    per_task: dict[str, dict] = {}
    for task in dict.fromkeys(t.task for t in trials):
        mine = [t for t in trials if t.task == task]
        k = sum(t.success for t in mine)
        lo, hi = wilson_interval(k, len(mine))
        per_task[task] = {"successes": k, "trials": len(mine), "success_rate": k / len(mine),
                          "ci95": [round(lo, 4), round(hi, 4)],
                          "mean_steps": float(np.mean([t.steps for t in mine]))}
    k, n = sum(t.success for t in trials), len(trials)
    lo, hi = wilson_interval(k, n)
    return {"per_task": per_task, "successes": k, "trials": n, "mean_success": k / n if n else 0.0,
            "task_mean_success": float(np.mean([v["success_rate"] for v in per_task.values()])),
            "ci95": [round(lo, 4), round(hi, 4)]}


@dataclass
class TrialPlan:
    """The trials every closed-loop evaluation runs (ours and the LeRobot peer's): same seeds, same limits."""

    trials: list[Trial]
    horizons: dict[str, int]
    seeds: list[int]
    record: set[int]  # trial indices whose frames become mp4s: the first seed of evenly spaced tasks


def plan_trials(cfg, suite_dir: Path, demos_dir: Path, suite: dict) -> TrialPlan:
    """Every suite task x the first eval.n_seeds held-out seeds, limited to factor x its longest expert demo."""
    rows = read_rows(suite_dir / "episodes.jsonl")
    horizons = {t: h for t, h in task_horizons(rows, cfg.evaluate.horizon_factor, cfg.sim.max_steps).items()
                if t in suite}
    seeds = json.loads((demos_dir / "eval_seeds.json").read_text())["seeds"][: cfg.eval.n_seeds]
    trials = [Trial(task, s) for task in horizons for s in seeds]
    videos = cfg.evaluate.videos
    every = max(1, len(horizons) // max(1, videos))
    tasks = list(horizons)
    first_seed = [i for i, t in enumerate(trials) if t.seed == seeds[0] and tasks.index(t.task) % every == 0]
    return TrialPlan(trials, horizons, seeds, set(first_seed[:videos]))


def write_evaluation(out_dir: Path, plan: TrialPlan, title: str, fields: dict) -> dict:
    """metrics.json (per-task successes and Wilson intervals), trials.csv, success.png and the recorded mp4s."""
    trials = plan.trials
    summary = summarise(trials)
    videos = out_dir / "videos"
    videos.mkdir(exist_ok=True)
    for i in sorted(plan.record):
        t = trials[i]
        outcome = "success" if t.success else "failure"
        write_preview_mp4({cam: np.stack(t.frames[cam]) for cam in CAMERAS},
                          videos / f"{t.task}_seed{t.seed}_{outcome}.mp4", CONTROL_HZ)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["task", "seed", "success", "steps"])
    writer.writerows([t.task, t.seed, int(t.success), t.steps] for t in trials)
    write_text_atomic(out_dir / "trials.csv", buf.getvalue())
    success_bars(summary["per_task"], out_dir / "success.png",
                 f"{title}: {summary['mean_success']:.2f} over {summary['trials']} trials")
    metrics = {**summary, **fields, "seeds": plan.seeds, "horizons": plan.horizons,
               "videos": sorted(p.name for p in videos.glob("*.mp4"))}
    write_json_atomic(out_dir / "metrics.json", metrics)
    return metrics


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    e = c.evaluate
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    policy_dir = ctx.inputs[e.policy]
    policy, extra = load_policy(policy_dir / "policy.pt")
    if extra.get("vision_hash") != vision_hash:
        raise CheckpointError(f"{policy_dir}/policy.pt was trained on another V ({extra.get('vision_hash')}); "
                              f"rerun stage={e.policy} force=true")
    suite_dir = ctx.inputs["demos"] if e.suite == "target" else ctx.inputs["play"]
    suite = TARGET_TASKS if e.suite == "target" else {k: v for k, v in PLAY_TASKS.items() if k != EXPLORE_TASK}
    plan = plan_trials(c, suite_dir, ctx.inputs["demos"], suite)
    ctx.logger.info("evaluate %s (%s) on %d tasks x %d seeds %s..%s", e.policy, policy_dir, len(plan.horizons),
                    len(plan.seeds), plan.seeds[0], plan.seeds[-1])
    run_trials(policy, vision, plan.trials, plan.horizons, c.sim.image_size, c.policy.execute, c.policy.flow_steps,
               plan.record, seed=training_seed(c), envs_at_once=e.envs, log=ctx.logger.info)
    write_evaluation(ctx.out_dir, plan, f"{e.policy} ({extra.get('losses')}, regime {extra.get('regime', '-')})",
                     {"policy_stage": e.policy, "policy_dir": str(policy_dir), "policy_extra": extra,
                      "suite": e.suite})


def _needs(cfg) -> tuple[str, ...]:
    e = cfg.evaluate
    return ("pretrain", "demos", *(("play",) if e.suite == "play" else ()), e.policy)


register(Rule(
    name="evaluate", run=run, needs=("pretrain", "demos"), dynamic_needs=_needs, version="2",  # 2: per-trial noise
    doc="closed-loop success of evaluate.policy on held-out initial states, per task with Wilson 95% CIs",
    keys=("seed", "train_seed", "sim.image_size", "sim.max_steps", "eval.n_seeds", "evaluate.policy", "evaluate.suite",
          "evaluate.horizon_factor", "evaluate.videos", "policy.execute", "policy.flow_steps"),
    runtime_keys=("evaluate.envs",),
    outputs=("metrics.json", "trials.csv", "success.png", "videos"),
))
