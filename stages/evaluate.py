"""Stage `evaluate policy=<stage>`: closed-loop success on held-out initial states, Wilson 95% intervals.

The trials (`dreamfoca.eval.trials`): every task of the suite (`evaluate.suite`: the target tasks, the
pretraining tasks that `play` recorded, or the novel tasks of `synth.novel_tasks`, all of them when null) x the
first eval.n_seeds of demos' held-out seeds, each limited to evaluate.horizon_factor x the longest expert demo
of its task (a novel task: of its scene), capped by sim.max_steps.
"""

from __future__ import annotations

from dreamfoca.artifacts import Demos, PolicyArtifact, Pretrain, Suite
from dreamfoca.eval.rollout import run_trials
from dreamfoca.eval.trials import TrialsConfig, plan_trials, scene_rows, write_evaluation
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.tasks import ALL_TASKS, EXPLORE_TASK, TARGET_TASKS, novel_tasks


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    e = c.evaluate
    pre = Pretrain(ctx.inputs["pretrain"], ctx.device)
    policy_dir = ctx.inputs[e.policy]
    policy, extra = PolicyArtifact(policy_dir).load(pre.vision_hash)
    demos = Demos(ctx.inputs["demos"])
    suite = Suite(ctx.inputs["play"]) if e.suite == "play" else demos
    rows = None
    if e.suite == "target":
        tasks = TARGET_TASKS
    elif e.suite == "play":  # the pretraining tasks the play stage recorded
        tasks = {r["task_name"]: ALL_TASKS[r["task_name"]] for r in suite.rows if r["task_name"] != EXPLORE_TASK}
    else:  # novel: prompt-only tasks, limited by their scene's longest demo
        tasks = {t.name: t for t in novel_tasks(c.synth.novel_tasks or "all")}
        rows = scene_rows(demos.rows, tasks)
    plan = plan_trials(suite, demos, tasks, TrialsConfig.from_cfg(c), rows)
    ctx.logger.info("evaluate %s (%s) on %d tasks x %d seeds %s..%s", e.policy, policy_dir, len(plan.horizons),
                    len(plan.seeds), plan.seeds[0], plan.seeds[-1])
    run_trials(policy, pre.vision, plan.trials, plan.horizons, c.sim.image_size, c.policy.execute,
               c.policy.flow_steps, plan.record, seed=training_seed(c), envs_at_once=e.envs, log=ctx.logger.info,
               device=ctx.device)
    write_evaluation(ctx.out_dir, plan, f"{e.policy} ({extra.get('losses')}, regime {extra.get('regime', '-')})",
                     {"policy_stage": e.policy, "policy_dir": str(policy_dir), "policy_extra": extra,
                      "suite": e.suite})


def _needs(cfg) -> tuple[str, ...]:
    e = cfg.evaluate
    return ("pretrain", "demos", *(("play",) if e.suite == "play" else ()), e.policy)


register(Rule(
    name="evaluate", run=run, needs=("pretrain", "demos"), dynamic_needs=_needs, version="2",
    doc="closed-loop success of evaluate.policy on held-out initial states, per task with Wilson 95% CIs",
    keys=("seed", "train_seed", "sim.image_size", *TrialsConfig.keys(), "evaluate.policy", "evaluate.suite",
          "policy.execute", "policy.flow_steps"),
    dynamic_keys=lambda cfg: ("synth.novel_tasks",) if cfg.evaluate.suite == "novel" else (),
    runtime_keys=("evaluate.envs",),
    outputs=("metrics.json", "trials.csv", "success.png", "videos"),
))
