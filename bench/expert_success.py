"""Scripted-expert success per task over many seeds (the paper drops failed expert episodes).

    python bench/expert_success.py [--seeds 50] [--suite target|play|multitask|novel] [--out expert_success.json]

`play` is the primitive play skills, `multitask` the pretraining suite's target-scene tasks (`SCENE_TASKS`),
`novel` the tasks that exist only as prompts (`NOVEL_TASKS`).
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dreamfoca.sim.env import TabletopEnv  # noqa: E402
from dreamfoca.sim.experts import ScriptedExpert  # noqa: E402
from dreamfoca.sim.tasks import EXPLORE_TASK, NOVEL_TASKS, PLAY_TASKS, SCENE_TASKS, TARGET_TASKS  # noqa: E402

SUITES = {"target": TARGET_TASKS, "play": {k: v for k, v in PLAY_TASKS.items() if k != EXPLORE_TASK},
          "multitask": SCENE_TASKS, "novel": NOVEL_TASKS}


def expert_success(task: str, seeds: range) -> tuple[list[bool], list[int]]:
    """Run the expert without rendering boxes (success depends only on physics)."""
    env = TabletopEnv(task)
    outcomes, lengths = [], []
    for seed in seeds:
        env.reset(seed=seed)
        expert = ScriptedExpert(env, seed)
        steps = 0
        while steps < env.max_steps:
            action = expert.act()
            if expert.done:
                break
            env.step(action)
            steps += 1
        outcomes.append(env.is_success())
        lengths.append(steps)
    return outcomes, lengths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--suite", choices=list(SUITES), default="target")
    ap.add_argument("--tasks", default="", help="comma-separated task names of the suite (default: all)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    suite = SUITES[args.suite]
    if args.tasks:
        suite = {n: suite[n] for n in args.tasks.split(",")}
    seeds = range(args.seed_start, args.seed_start + args.seeds)
    table = {}
    for name in tqdm(suite, desc="tasks"):
        ok, lengths = expert_success(name, seeds)
        failed = [s for s, o in zip(seeds, ok, strict=True) if not o]
        table[name] = {"success_rate": float(np.mean(ok)), "n": len(ok), "failed_seeds": failed,
                       "mean_length": float(np.mean(lengths))}
    print(f"{'task':36s} {'success':>8s} {'n':>4s} {'len':>6s}  failed seeds")
    for name, row in table.items():
        print(f"{name:36s} {row['success_rate']:8.2f} {row['n']:4d} {row['mean_length']:6.1f}  {row['failed_seeds']}")
    print(f"min success {min(r['success_rate'] for r in table.values()):.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(table, f, indent=2)


if __name__ == "__main__":
    main()
