"""Build a suite's demonstration dataset: generate expert episodes, then write them as one LeRobot dataset.

Shared by the `demos` (target tasks) and `play` (pretraining skills) stages. Outputs in the stage dir:
`dataset/` (LeRobot v3), `episodes.jsonl` (per-episode task name, family, seed, length), `expert_stats.json`
(expert success per task over the attempts made) and `montage.png`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from dreamfoca.atomic import write_json_atomic, write_jsonl_atomic
from dreamfoca.data.generate import attempt_stats, generate_episodes, load_episode
from dreamfoca.data.lerobot_io import write_dataset
from dreamfoca.data.preview import first_last_montage
from dreamfoca.sim.tasks import Task


def build_suite_dataset(out_dir: Path, name: str, tasks: list[Task], n_per_task: dict[str, int], seed_start: int,
                        max_attempts: int, repo_id: str, image_size: int, max_steps: int, workers: int,
                        logger: logging.Logger) -> dict[str, list[int]]:
    """Writes the suite into `out_dir` (stage `name`); returns task name -> dataset episode indices (episodes are
    ordered by task, then seed). `episode_cache/` keeps every attempt, so an interrupted build resumes."""
    cache = out_dir / "episode_cache"
    names = [t.name for t in tasks]
    selected: dict[str, list[int]] = {}
    for n in sorted(set(n_per_task.values())):
        group = [t for t in names if n_per_task[t] == n]
        selected |= generate_episodes(group, n, seed_start, max_attempts, cache, image_size, max_steps,
                                      workers=workers, desc=f"{name} episodes", logger=logger)
    rows, by_task = [], {t: [] for t in names}
    family = {t.name: t.family for t in tasks}
    for t in names:
        for seed in selected[t]:
            ep = load_episode(cache, t, seed)
            by_task[t].append(len(rows))
            rows.append({"episode_index": len(rows), "task_name": t, "family": family[t], "seed": seed,
                         "instruction": ep.instruction, "length": len(ep), "success": ep.success})

    def episodes():
        for r in rows:
            yield load_episode(cache, r["task_name"], r["seed"])

    count = write_dataset(episodes(), out_dir / "dataset", image_size, repo_id=repo_id, overwrite=True,
                          total=len(rows), desc=f"{name} dataset")
    logger.info("wrote %d episodes to %s", count, out_dir / "dataset")
    write_jsonl_atomic(out_dir / "episodes.jsonl", rows)
    write_json_atomic(out_dir / "expert_stats.json", attempt_stats(names, cache, selected))
    first = [load_episode(cache, t, selected[t][0]) for t in names if selected[t]]
    first_last_montage(first, out_dir / "montage.png", title=f"{name}: first and last frames")
    return by_task
