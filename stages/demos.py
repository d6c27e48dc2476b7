"""Stage `demos`: the target tasks' demonstration superset, its nested regimes and held-out eval seeds."""

from __future__ import annotations

from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.regimes import regime_subsets
from dreamfoca.data.suite_dataset import build_suite_dataset
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.tasks import TARGET_TASKS, resolve_tasks


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    tasks = resolve_tasks(c.demos.tasks, TARGET_TASKS)
    n = c.demos.episodes_per_task
    by_task = build_suite_dataset(ctx.out_dir, ctx.rule.name, tasks, {t.name: n for t in tasks}, c.demos.seed_start,
                                  c.demos.max_attempts_factor * n, "dreamfoca/demos", c.sim.image_size,
                                  c.sim.max_steps, ctx.workers, ctx.logger)
    write_json_atomic(ctx.out_dir / "regimes.json", {
        "regimes": regime_subsets(by_task, list(c.demos.regimes), c.seed),
        "per_task": {t: len(v) for t, v in by_task.items()},
    })
    demo_range = [c.demos.seed_start, c.demos.seed_start + c.demos.max_attempts_factor * n]
    write_json_atomic(ctx.out_dir / "eval_seeds.json", {
        "seeds": list(range(c.eval.seed_start, c.eval.seed_start + c.eval.n_seeds)),
        "tasks": [t.name for t in tasks],
        "demo_seed_range": demo_range,
        "note": "evaluation initial states; disjoint from every demo attempt seed",
    })


register(Rule(
    name="demos", run=run, version="3",
    doc="expert demonstrations of the target tasks as a LeRobot dataset, regimes and eval seeds",
    keys=("seed", "sim.image_size", "sim.max_steps", "demos.tasks", "demos.episodes_per_task",
          "demos.seed_start", "demos.max_attempts_factor", "demos.regimes", "eval.seed_start", "eval.n_seeds"),
    outputs=("dataset", "episodes.jsonl", "regimes.json", "eval_seeds.json", "expert_stats.json", "montage.png"),
))
