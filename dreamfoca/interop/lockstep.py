"""Closed-loop trials for any chunking policy, stepped in lockstep like `dreamfoca.eval.rollout`.

Same trials, same seeds, same per-task step limits and the same receding-horizon execution as our
`evaluate` stage (every env that has run out of planned actions is observed and re-planned in one batched
call), so a peer policy's success rates are comparable cell for cell. The planner is the only difference.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm import tqdm

from dreamfoca.eval.rollout import Trial
from dreamfoca.sim.env import CAMERAS, TabletopEnv

# (observations, instructions) -> (B, n, 4) actions, n >= 1 executed before the next re-plan
Planner = Callable[[list[dict], list[str]], np.ndarray]


def run_lockstep(planner: Planner, trials: list[Trial], horizons: dict[str, int], image_size: int,
                 record: set[int], envs_at_once: int = 50, log: Callable[[str], None] | None = None) -> list[Trial]:
    """Run every trial (in waves of `envs_at_once`); trials whose index is in `record` keep their frames."""
    order = sorted(range(len(trials)), key=lambda i: (trials[i].seed, i))
    pool: dict[str, list[TabletopEnv]] = {}
    bar = tqdm(total=len(trials), desc="peer evaluate")
    for lo in range(0, len(order), envs_at_once):
        wave = order[lo:lo + envs_at_once]
        envs: dict[int, TabletopEnv] = {}
        for i in wave:
            free = pool.setdefault(trials[i].task, [])
            envs[i] = free.pop() if free else TabletopEnv(trials[i].task, image_size=image_size,
                                                          max_steps=horizons[trials[i].task])
        obs: dict[int, dict | None] = {i: envs[i].reset(seed=trials[i].seed)[0] for i in wave}
        plans: dict[int, list[np.ndarray]] = {i: [] for i in wave}
        active = set(wave)
        for i in wave:
            if i in record:
                trials[i].frames = {c: [obs[i]["pixels"][c]] for c in CAMERAS}
        while active:
            need = sorted(i for i in active if not plans[i])
            if need:
                for i in need:
                    if obs[i] is None:
                        obs[i] = envs[i].observe()
                chunks = planner([obs[i] for i in need], [envs[i].task_description() for i in need])
                for j, i in enumerate(need):
                    plans[i] = list(chunks[j])
            for i in sorted(active):
                success, truncated = envs[i].advance(plans[i].pop(0))
                obs[i] = envs[i].observe() if i in record else None  # others render only to re-plan
                trials[i].steps += 1
                if i in record:
                    for c in CAMERAS:
                        trials[i].frames[c].append(obs[i]["pixels"][c])
                if success or truncated:
                    trials[i].success = bool(success)
                    active.discard(i)
                    bar.update(1)
        for i, env in envs.items():
            pool[trials[i].task].append(env)
        if log:
            done = [trials[i] for i in order[: lo + len(wave)]]
            log(f"peer evaluate: {len(done)}/{len(trials)} trials, success so far "
                f"{np.mean([t.success for t in done]):.3f}")
    for envs_of_task in pool.values():
        for env in envs_of_task:
            env.close()
    bar.close()
    return trials
