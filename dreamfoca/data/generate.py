"""Generate expert episodes for many tasks in parallel, resumably.

Each attempt (task, seed) is cached as one file written atomically: `<task>/<seed>.npz` for a success,
`<task>/<seed>.fail` for a dropped failure. A killed run restarts where it stopped, and the selected
episodes are the first `n` successful seeds of each task, whatever the worker count or interruption.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dreamfoca.atomic import write_text_atomic
from dreamfoca.data.recording import Episode, record_episode
from dreamfoca.errors import UserFacingError

_ENVS: dict = {}


@dataclass(frozen=True)
class Job:
    task: str
    seed: int
    image_size: int
    max_steps: int
    cache_dir: str


def _attempt(job: Job) -> tuple[str, int, bool, int]:
    """Worker: record one attempt and cache it. Returns (task, seed, success, length)."""
    from dreamfoca.sim.env import TabletopEnv

    key = (job.task, job.image_size, job.max_steps)
    if key not in _ENVS:
        _ENVS[key] = TabletopEnv(job.task, image_size=job.image_size, max_steps=job.max_steps)
    ep = record_episode(_ENVS[key], job.seed)
    task_dir = Path(job.cache_dir) / job.task
    if ep.success:
        ep.save(task_dir / f"{job.seed}.npz")
    else:
        write_text_atomic(task_dir / f"{job.seed}.fail", json.dumps({"seed": job.seed, "length": len(ep)}))
    return job.task, job.seed, ep.success, len(ep)


def _cached(task_dir: Path) -> dict[int, bool]:
    out: dict[int, bool] = {}
    for p in task_dir.glob("*.npz"):
        out[int(p.stem)] = True
    for p in task_dir.glob("*.fail"):
        out[int(p.stem)] = False
    return out


class ExpertFailure(UserFacingError, RuntimeError):
    pass


def generate_episodes(tasks: list[str], n_per_task: int, seed_start: int, max_attempts: int, cache_dir: Path,
                      image_size: int, max_steps: int, workers: int = 1, desc: str = "episodes",
                      logger=None) -> dict[str, list[int]]:
    """Fill the cache until every task has `n_per_task` successes; returns task -> selected seeds."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    for t in tasks:
        (cache_dir / t).mkdir(exist_ok=True)
    tried = {t: _cached(cache_dir / t) for t in tasks}
    total = n_per_task * len(tasks)
    bar = tqdm(total=total, desc=desc, initial=sum(min(n_per_task, sum(v.values())) for v in tried.values()))
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers) if workers > 1 else None
    try:
        while True:
            jobs: list[Job] = []
            for t in tasks:
                successes = sum(tried[t].values())
                if successes >= n_per_task:
                    continue
                untried = [s for s in range(seed_start, seed_start + max_attempts) if s not in tried[t]]
                if not untried:
                    raise ExpertFailure(
                        f"the expert for task {t!r} succeeded {successes}/{n_per_task} times in {max_attempts} "
                        f"attempts; raise demos.max_attempts_factor or fix the expert")
                jobs += [Job(t, s, image_size, max_steps, str(cache_dir)) for s in untried[:n_per_task - successes]]
            if not jobs:
                break
            results = pool.imap_unordered(_attempt, jobs) if pool else map(_attempt, jobs)
            for task, seed, success, length in results:
                tried[task][seed] = success
                if success and sum(tried[task].values()) <= n_per_task:
                    bar.update(1)
                if logger:
                    logger.info("%s seed %d: %s (%d steps)", task, seed, "ok" if success else "dropped", length)
    finally:
        bar.close()
        if pool:
            pool.close()
            pool.join()
    return {t: sorted(s for s, ok in tried[t].items() if ok)[:n_per_task] for t in tasks}


def attempt_stats(tasks: list[str], cache_dir: Path, selected: dict[str, list[int]]) -> dict[str, dict]:
    """Per task: expert success over the attempts made up to the last selected seed."""
    stats = {}
    for t in tasks:
        tried = _cached(cache_dir / t)
        last = max(selected[t]) if selected[t] else -1
        considered = [ok for s, ok in tried.items() if s <= last]
        stats[t] = {"attempts": len(considered), "successes": int(np.sum(considered)),
                    "success_rate": float(np.mean(considered)) if considered else 0.0}
    return stats


def load_episode(cache_dir: Path, task: str, seed: int) -> Episode:
    return Episode.load(cache_dir / task / f"{seed}.npz")
