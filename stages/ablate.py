"""Stage `ablate`: methods × regimes × seeds, each cell an ordinary cached `evaluate` (so the grid resumes).

Methods (the paper's table): baseline; IGM (DreamGen: IDM pseudo-labels + policy); FOCA(Imp) = fm+imp on real
demos; FOCA(D.G.) = phase 1 (implicit on synthetic videos) → phase 2 (fm+imp on real demos); FOCA(full) =
fm+exp+imp on real demos. Where synthetic videos help: `*_oracle` runs a recipe on the simulator's videos of
the same synthesis plan (a perfect world model), `foca_cotrain` keeps the videos in phase 2's minibatches, and
`igm_real` pseudo-labels the regime's own demo videos (labelling and mixing without new content). The stage's
hash covers the whole configuration, so any change re-plans the grid; cells whose stages are already done are
reused. Optional peer row: `act` = LeRobot's ACT (stage `peer`). Every path it writes is relative to the
outputs root.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from dreamfoca.artifacts import Evaluation
from dreamfoca.atomic import write_json_atomic, write_text_atomic
from dreamfoca.data.regimes import regime_size
from dreamfoca.eval.report import bar_plots, regime_curve, render_report, write_results_csv
from dreamfoca.pipeline.checks import cross_errors
from dreamfoca.pipeline.config import ConfigError, closest, training_seed
from dreamfoca.pipeline.dag import PlannedStage, Rule, StageContext, build_seconds, done_record, plan, register
from dreamfoca.pipeline.executor import Cell, run_cells
from dreamfoca.sim.tasks import novel_tasks

ORACLE = {"synthesize.source": "oracle"}  # the same synthesis plan, rolled out by the simulator
DG = {"evaluate.policy": "phase2", "phase1.losses": "imp", "phase2.losses": "fm+imp"}
COTRAIN_FRACTION = 0.25  # foca_cotrain's share of synthetic rows per phase-2 minibatch
METHODS: dict[str, tuple[str, dict]] = {
    "baseline": ("baseline", {"evaluate.policy": "baseline"}),
    # the baseline from random init whatever `policy.init` says: against `baseline` under policy.init=pretrained,
    # what the base VLA is worth (under scratch the two are the same cell)
    "baseline_scratch": ("baseline from scratch", {"evaluate.policy": "baseline", "policy.init": "scratch"}),
    "igm": ("IGM (DreamGen)", {"evaluate.policy": "igm"}),
    "foca_imp": ("FOCA(Imp)", {"evaluate.policy": "foca", "foca.losses": "fm+imp"}),
    "foca_dg": ("FOCA(D.G.)", {**DG, "phase2.synthetic_fraction": 0.0}),
    "foca_full": ("FOCA(full)", {"evaluate.policy": "foca", "foca.losses": "fm+exp+imp"}),
    "foca_dg_oracle": ("FOCA(D.G.) oracle videos", {**DG, "phase2.synthetic_fraction": 0.0, **ORACLE}),
    "foca_cotrain": ("FOCA co-train", {**DG, "phase2.synthetic_fraction": COTRAIN_FRACTION}),
    "foca_cotrain_oracle": ("FOCA co-train oracle videos", {**DG, "phase2.synthetic_fraction": COTRAIN_FRACTION,
                                                             **ORACLE}),
    "igm_oracle": ("IGM oracle videos", {"evaluate.policy": "igm", "igm.pseudo_source": "synthetic", **ORACLE}),
    "igm_real": ("IGM real-video labels", {"evaluate.policy": "igm", "igm.pseudo_source": "real"}),
    # IGM on only the videos whose labels replay to their instruction: what the replay test is worth as a filter
    "igm_replay": ("IGM replay-filtered", {"evaluate.policy": "igm", "igm.replay_filter": True}),
    # IGM whose hand labels are the path each video was drawn along (a hand track's plan), not the path read off it
    "igm_plan": ("IGM plan labels", {"evaluate.policy": "igm", "igm.labels": "plan"}),
    "act": ("LeRobot ACT (peer)", {}),
}
# paired comparisons in report.md (A against B), where the grid has both: every method against the baseline, then
# the decomposition (+ world-model videos in phase 1 or co-trained over implicit alone, the same with oracle videos
# (what a perfect world model would add), + oracle videos over the world model's),
# the two recipes against each other, DreamGen's pseudo-labels against implicit alone and FOCA(D.G.) against them
# (the same videos, used two ways), and IGM against its oracle, its labels of real videos, its replay filter and
# its plan labels
PAIRS = [*((m, "baseline") for m in METHODS if m != "baseline"), ("foca_dg", "foca_imp"),
         ("foca_cotrain", "foca_imp"), ("foca_dg_oracle", "foca_imp"), ("foca_cotrain_oracle", "foca_imp"),
         ("foca_dg", "foca_dg_oracle"), ("foca_cotrain_oracle", "foca_cotrain"),
         ("foca_cotrain", "foca_dg"), ("igm", "foca_imp"), ("foca_dg", "igm"), ("igm", "igm_oracle"),
         ("igm", "igm_real"), ("igm_replay", "igm"), ("igm_plan", "igm"), ("igm_plan", "igm_oracle")]
NOVEL_TITLE = ("# Novel tasks: instructions demonstrated nowhere (synth.novel_tasks), known to a method only through "
               "the synthetic videos of them")
# methods whose cell is another stage writing evaluate's metrics.json schema (stages/peer.py)
CELL_STAGE = {"act": "peer"}
SECTIONS = ("seed", "train_seed", "regime", "seeds", "sim", "demos", "play", "eval", "annotate", "vision",
            "worldmodel", "synthesize", "synth", "critic", "policy", "foca", "phase1", "phase2", "evaluate", "idm",
            "igm", "peer", "ablate.methods", "ablate.regimes")
# how the cells are run, never what they compute: not hashed
RUNTIME = ("ablate.executor", "ablate.cpus_per_cell", "ablate.gpus_per_cell", "ray.address")


def check_methods(c: DictConfig) -> None:
    """ablate.methods must name one or more rows of METHODS, and each method's overrides must leave a valid config
    (the rules relating keys, `checks.cross_errors`), so no cell fails for its config after the grid has started."""
    unknown = [m for m in c.ablate.methods if m not in METHODS]
    if unknown or not c.ablate.methods:
        hint = closest(unknown[0], list(METHODS)) if unknown else ""
        raise ConfigError(f"ablate.methods={list(c.ablate.methods)} has unknown {unknown}{hint}; "
                          f"name one or more of {list(METHODS)}")
    for m in c.ablate.methods:
        if errors := cross_errors(overridden(c, METHODS[m][1])):
            raise ConfigError(f"ablate.methods has {m}, whose cells would run with {errors[0]}")


def overridden(c: DictConfig, overrides: dict) -> DictConfig:
    """A resolved copy of `c` with `overrides` (dotted keys) set."""
    cfg = OmegaConf.create(OmegaConf.to_container(c, resolve=True))
    for k, v in overrides.items():
        OmegaConf.update(cfg, k, v, merge=False)
    return cfg


def grid(c: DictConfig, outputs: Path) -> Iterator[tuple[str, int, int, dict, DictConfig, list[PlannedStage]]]:
    """Every cell (method, regime, training seed, overrides, its config, its planned stages), in run order."""
    methods = list(c.ablate.methods)
    check_methods(c)
    for g in list(c.ablate.regimes) or [c.regime]:
        for seed in [training_seed(c) + k for k in range(c.seeds)]:  # training seeds; upstream is shared
            for m in methods:
                yield m, g, seed, *cell(c, m, g, seed, outputs)


def cell(c: DictConfig, method: str, regime: int, seed: int, outputs: Path,
         extra: dict | None = None) -> tuple[dict, DictConfig, list[PlannedStage]]:
    """One cell of the grid over `c`: (its overrides, its config, its planned stages). `extra` overrides go on top
    of the method's (a sweep of one of its knobs)."""
    # train_seed equal to seed is left null, so a seeds=1 grid reuses the plain stages' results
    overrides = {**METHODS[method][1], **(extra or {}), "regime": regime,
                 "train_seed": None if seed == c.seed else seed}
    cfg = overridden(c, overrides)
    return overrides, cfg, plan(CELL_STAGE.get(method, "evaluate"), cfg, outputs)


def novel_grid(cells: list[tuple], outputs: Path) -> Iterator[tuple[str, int, int, dict, DictConfig,
                                                                       list[PlannedStage]]]:
    """With `synth.novel_tasks` set: each cell of `grid` again, evaluated on the novel tasks (the same policy,
    `evaluate.suite=novel`). The peer (its own evaluation stage) has no novel row."""
    for m, g, seed, overrides, cfg, _ in cells:
        if m in CELL_STAGE or not novel_tasks(cfg.synth.novel_tasks):
            continue
        novel = overridden(cfg, {"evaluate.suite": "novel"})
        yield m, g, seed, {**overrides, "evaluate.suite": "novel"}, novel, plan("evaluate", novel, outputs)


def _collect(cells: list[tuple], outputs: Path) -> tuple[list[dict], list[dict], dict[tuple[str, int], dict]]:
    """(results.csv rows, cells.json entries, (method, regime) -> per-trial successes) of finished cells."""
    rows, entries = [], []
    trials: dict[tuple[str, int], dict] = {}
    for m, g, seed, overrides, _, planned in cells:
        ev = planned[-1].out_dir
        evaluation = Evaluation(ev)
        metrics = evaluation.metrics
        evaluate_dir, policy = _relative(ev, outputs), _relative(_in_plan(metrics["policy_dir"], planned), outputs)
        trials.setdefault((m, g), {}).update(evaluation.seeded_trials(seed))
        entries.append({"method": m, "regime": g, "seed": seed, "overrides": overrides,
                        "evaluate_dir": evaluate_dir, "policy_dir": policy,
                        "trials": metrics["trials"], "successes": metrics["successes"],
                        "stages": [_stage_time(p, outputs) for p in planned]})
        for task, r in metrics["per_task"].items():
            rows.append({"method": m, "regime": g, "seed": seed, "task": task,
                         "successes": r["successes"], "trials": r["trials"],
                         "success_rate": r["success_rate"], "ci95_lo": r["ci95"][0], "ci95_hi": r["ci95"][1],
                         "evaluate_dir": evaluate_dir, "policy_dir": policy})
    return rows, entries, trials


def _statuses(planned: list[PlannedStage]) -> str:
    return ", ".join(f"{p.rule.name}={p.status}" for p in planned)


def dry_run_lines(c: DictConfig, outputs: Path) -> list[str]:
    return [f"cell {m} regime {g} seed {seed}: {_statuses(planned)}" for m, g, seed, _, _, planned in grid(c, outputs)]


def _relative(path: Path | str, outputs: Path) -> str:
    """A stage dir as `<stage>/<hash>`, relative to the outputs root: the same on every machine."""
    return str(Path(path).resolve().relative_to(outputs.resolve()))


def _in_plan(recorded: str, planned: list[PlannedStage]) -> Path:
    """A path an evaluation recorded (absolute, under the outputs root it was built in, which may since have
    been moved or copied) as the same place under this plan's stage dirs: matched by its `<stage>/<hash>`."""
    parts = Path(recorded).parts
    for p in planned:
        for i in range(len(parts) - 1):
            if parts[i:i + 2] == (p.rule.name, p.hash):
                return p.out_dir.joinpath(*parts[i + 2:])
    raise ValueError(f"{recorded} is in none of the cell's stage dirs; rebuild its evaluation (force=true)")


def _stage_time(p: PlannedStage, outputs: Path) -> dict:
    """A cell's stage with the wall seconds of its build over every attempt (whenever and wherever it ran)."""
    return {"stage": p.rule.name, "dir": _relative(p.out_dir, outputs), "seconds": build_seconds(p.out_dir),
            "finished": done_record(p.out_dir).get("finished")}


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    methods = list(c.ablate.methods)
    regimes = list(c.ablate.regimes) or [c.regime]
    outputs = ctx.outputs
    grid_cells = list(grid(c, outputs))
    novel_cells = list(novel_grid(grid_cells, outputs))
    for m, g, seed, _, _, planned in grid_cells:
        ctx.logger.info("cell %s regime %s seed %s: %s", m, g, seed, _statuses(planned))
    a = c.ablate

    def report(line: str) -> None:
        ctx.logger.info(line)
        tqdm.write(line)

    # a round is one regime's one training seed, every method: a grid stopped part-way leaves whole tables
    rounds = {key: k for k, key in enumerate(dict.fromkeys((g, seed) for _, g, seed, *_ in grid_cells))}
    run_cells([Cell(f"{m} regime {g} seed {seed}{' novel' if cells is novel_cells else ''}", planned[-1].rule.name,
                    cfg, planned, rounds[g, seed])
               for cells in (grid_cells, novel_cells) for m, g, seed, _, cfg, planned in cells],
              a.executor, report, register="stages", cpus_per_cell=a.cpus_per_cell, gpus_per_cell=a.gpus_per_cell,
              address=c.ray.address)
    rows, cells, trials = _collect(grid_cells, outputs)
    labels = {m: METHODS[m][0] for m in methods}
    write_results_csv(rows, ctx.out_dir / "results.csv")
    bar_plots(rows, methods, labels, regimes, ctx.out_dir)
    if len(regimes) > 1:
        regime_curve(rows, methods, labels, {g: regime_size(g, c.demos.episodes_per_task) for g in regimes},
                     ctx.out_dir)
    text = render_report(rows, methods, labels, regimes, cells, trials, PAIRS)
    if novel_cells:  # the same policies on the prompt-only tasks: their own table, paired stats included
        n_rows, n_cells, n_trials = _collect(novel_cells, outputs)
        write_results_csv(n_rows, ctx.out_dir / "results_novel.csv")
        novel_methods = [m for m in methods if m not in CELL_STAGE]
        text += "\n" + render_report(n_rows, novel_methods, labels, regimes, n_cells, n_trials, PAIRS,
                                     title=NOVEL_TITLE)
        cells += n_cells
    write_text_atomic(ctx.out_dir / "report.md", text)
    write_json_atomic(ctx.out_dir / "cells.json", cells)


register(Rule(
    name="ablate", run=run, version="2",
    doc="methods x regimes x seeds (each cell a cached evaluate): results.csv, report.md, bar plots",
    keys=SECTIONS, runtime_keys=RUNTIME, dry_run_lines=dry_run_lines, check=check_methods,
    outputs=("results.csv", "report.md", "cells.json", "success_by_method.png"),
))
