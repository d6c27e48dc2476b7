"""Build a suite's demonstration dataset: generate expert episodes, then write them as one LeRobot dataset.

Shared by the `demos` (target tasks) and `play` (pretraining skills) stages. Outputs in the stage dir:
`dataset/` (LeRobot v3), `episodes.jsonl` (per-episode task name, family, seed, length), `expert_stats.json`
(expert success per task over the attempts made) and `montage.png`.
"""

from __future__ import annotations

from dreamfoca.atomic import write_jsonl_atomic
from dreamfoca.data.generate import attempt_stats, generate_episodes, load_episode
from dreamfoca.data.lerobot_io import write_dataset
from dreamfoca.data.preview import first_last_montage
from dreamfoca.pipeline.dag import StageContext, write_json_atomic
from dreamfoca.sim.tasks import Task


def build_suite_dataset(ctx: StageContext, tasks: list[Task], n_per_task: dict[str, int], seed_start: int,
                        max_attempts: int, repo_id: str) -> dict[str, list[int]]:
    """Returns task name -> dataset episode indices (episodes are ordered by task, then seed)."""
    cache = ctx.out_dir / "episode_cache"
    names = [t.name for t in tasks]
    selected: dict[str, list[int]] = {}
    for n in sorted(set(n_per_task.values())):
        group = [t for t in names if n_per_task[t] == n]
        selected |= generate_episodes(group, n, seed_start, max_attempts, cache, ctx.cfg.sim.image_size,
                                      ctx.cfg.sim.max_steps, workers=ctx.workers, desc=f"{ctx.rule.name} episodes",
                                      logger=ctx.logger)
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

    count = write_dataset(episodes(), ctx.out_dir / "dataset", ctx.cfg.sim.image_size, repo_id=repo_id,
                          overwrite=True, total=len(rows), desc=f"{ctx.rule.name} dataset")
    ctx.logger.info("wrote %d episodes to %s", count, ctx.out_dir / "dataset")
    write_jsonl_atomic(ctx.out_dir / "episodes.jsonl", rows)
    write_json_atomic(ctx.out_dir / "expert_stats.json", attempt_stats(names, cache, selected))
    first = [load_episode(cache, t, selected[t][0]) for t in names if selected[t]]
    first_last_montage(first, ctx.out_dir / "montage.png", title=f"{ctx.rule.name}: first and last frames")
    return by_task
