"""The trials of a closed-loop evaluation (ours and the LeRobot peer's alike) and the files that report them.

Initial states are the demos stage's held-out eval seeds (a range disjoint from every demo and play seed).
Each task's step limit is `horizon_factor` x the longest expert demo of that task (capped by the episode limit),
so a policy gets time to recover but failures do not run for minutes.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from dreamfoca.artifacts import Demos, Suite
from dreamfoca.atomic import write_json_atomic, write_text_atomic
from dreamfoca.configuration import FromConfig
from dreamfoca.data.preview import write_preview_mp4
from dreamfoca.eval.plots import success_bars
from dreamfoca.eval.rollout import Trial
from dreamfoca.eval.stats import wilson_interval
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ


def task_horizons(rows: list[dict], factor: float, cap: int) -> dict[str, int]:
    """Per task: factor x its longest expert demo, at least 1, at most `cap` steps."""
    longest: dict[str, int] = {}
    for r in rows:
        longest[r["task_name"]] = max(longest.get(r["task_name"], 0), int(r["length"]))
    return {t: min(cap, max(1, math.ceil(factor * n))) for t, n in longest.items()}


def summarise(trials: list[Trial]) -> dict:
    """Per-task and overall successes with Wilson 95% intervals."""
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
    """The trials every closed-loop evaluation runs: same seeds, same limits."""

    trials: list[Trial]
    horizons: dict[str, int]
    seeds: list[int]
    record: set[int]  # trial indices whose frames become mp4s: the first seed of evenly spaced tasks


@dataclass(frozen=True)
class TrialsConfig(FromConfig):
    """Which trials a closed-loop evaluation runs: the first n_seeds (eval.n_seeds) held-out initial states per
    task, each limited to horizon_factor (evaluate.horizon_factor) x the task's longest expert demo and at most
    max_steps (sim.max_steps); the first seed of `videos` (evaluate.videos) evenly spaced tasks is recorded."""

    YAML: ClassVar[dict[str, str]] = {"n_seeds": "eval.n_seeds", "horizon_factor": "evaluate.horizon_factor",
                                      "max_steps": "sim.max_steps", "videos": "evaluate.videos"}

    n_seeds: int
    horizon_factor: float
    max_steps: int
    videos: int


def scene_rows(rows: list[dict], tasks: dict) -> list[dict]:
    """Length rows for tasks without demos (the novel ones): every demo of a task in the same scene counts as
    theirs, so a novel task gets its scene's longest expert demo as its step limit."""
    from dreamfoca.sim.tasks import ALL_TASKS

    return [{"task_name": name, "length": r["length"]} for name, t in tasks.items() for r in rows
            if ALL_TASKS[r["task_name"]].scene == t.scene]


def plan_trials(suite: Suite, demos: Demos, tasks: dict, cfg: TrialsConfig, rows: list[dict] | None = None
                ) -> TrialPlan:
    """Every task of `suite` in `tasks` x the first n_seeds held-out seeds, limited by its longest expert demo
    (in `rows`, default the suite's)."""
    rows = suite.rows if rows is None else rows
    horizons = {t: h for t, h in task_horizons(rows, cfg.horizon_factor, cfg.max_steps).items() if t in tasks}
    seeds = demos.eval_seeds(cfg.n_seeds)
    trials = [Trial(task, s) for task in horizons for s in seeds]
    every = max(1, len(horizons) // max(1, cfg.videos))
    names = list(horizons)
    first_seed = [i for i, t in enumerate(trials) if t.seed == seeds[0] and names.index(t.task) % every == 0]
    return TrialPlan(trials, horizons, seeds, set(first_seed[: cfg.videos]))


def write_trial_videos(trials: list[Trial], out_dir: Path) -> list[Path]:
    """One agentview | wrist mp4 per recorded trial, named `<task>_seed<seed>_<success|failure>.mp4`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for t in trials:
        path = out_dir / f"{t.task}_seed{t.seed}_{'success' if t.success else 'failure'}.mp4"
        write_preview_mp4({cam: np.stack(t.frames[cam]) for cam in CAMERAS}, path, CONTROL_HZ)
        paths.append(path)
    return paths


def write_evaluation(out_dir: Path, plan: TrialPlan, title: str, fields: dict) -> dict:
    """metrics.json (per-task successes and Wilson intervals), trials.csv, success.png and the recorded mp4s."""
    trials = plan.trials
    summary = summarise(trials)
    videos = out_dir / "videos"
    write_trial_videos([trials[i] for i in sorted(plan.record)], videos)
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
