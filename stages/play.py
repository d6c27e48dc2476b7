"""Stage `play`: the pretraining suite — primitive skills and exploration, and (`play.tasks=multitask`) the
target scenes' other tasks; never a target task."""

from __future__ import annotations

from dreamfoca.data.suite_dataset import build_suite_dataset
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.tasks import EXPLORE_TASK, pretraining_tasks


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    tasks = pretraining_tasks(c.play.tasks)
    counts = {t.name: c.play.explore_episodes if t.name == EXPLORE_TASK else c.play.episodes_per_task
              for t in tasks}
    tasks = [t for t in tasks if counts[t.name] > 0]
    build_suite_dataset(ctx.out_dir, ctx.rule.name, tasks, counts, c.play.seed_start, 2 * max(counts.values()),
                        "dreamfoca/play", c.sim.image_size, c.sim.max_steps, ctx.workers, ctx.logger)


register(Rule(
    name="play", run=run, version="1",
    doc="pretraining data: reach / lift / push / place skills and exploration (+ the multitask suite)",
    keys=("sim.image_size", "sim.max_steps", "play.tasks", "play.episodes_per_task", "play.explore_episodes",
          "play.seed_start"),
    outputs=("dataset", "episodes.jsonl", "expert_stats.json", "montage.png"),
))
