"""Stage `ablate`: methods × regimes × seeds, each cell an ordinary cached `evaluate` (so the grid resumes).

Methods (the paper's table): baseline; IGM (DreamGen: IDM pseudo-labels + policy); FOCA(Imp) = fm+imp on real
demos; FOCA(D.G.) = phase 1 (implicit on synthetic videos) → phase 2 (fm+imp on real demos); FOCA(full) =
fm+exp+imp on real demos. The stage's hash covers the whole configuration, so any change re-plans the grid;
cells whose stages are already done are reused. Optional peer row: `act` = LeRobot's ACT (stage `peer`).
"""

from __future__ import annotations

import json

from omegaconf import OmegaConf

from dreamfoca.atomic import write_text_atomic
from dreamfoca.eval.report import bar_plots, render_report, write_results_csv
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, execute, plan, register, write_json_atomic

METHODS: dict[str, tuple[str, dict]] = {
    "baseline": ("baseline", {"evaluate.policy": "baseline"}),
    "igm": ("IGM (DreamGen)", {"evaluate.policy": "igm"}),
    "foca_imp": ("FOCA(Imp)", {"evaluate.policy": "foca", "foca.losses": "fm+imp"}),
    "foca_dg": ("FOCA(D.G.)", {"evaluate.policy": "phase2", "phase1.losses": "imp", "phase2.losses": "fm+imp"}),
    "foca_full": ("FOCA(full)", {"evaluate.policy": "foca", "foca.losses": "fm+exp+imp"}),
    "act": ("LeRobot ACT (peer)", {}),
}
# methods whose cell is another stage writing evaluate's metrics.json schema (stages/peer.py)
CELL_STAGE = {"act": "peer"}
SECTIONS = ("seed", "train_seed", "regime", "seeds", "sim", "demos", "play", "eval", "annotate", "vision",
            "worldmodel", "synth", "critic", "policy", "foca", "phase1", "phase2", "evaluate", "idm", "igm", "peer",
            "ablate")


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    methods = list(c.ablate.methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"ablate.methods has unknown {unknown}; valid: {list(METHODS)}")
    regimes = list(c.ablate.regimes) or [c.regime]
    seeds = [training_seed(c) + k for k in range(c.seeds)]  # training seeds; upstream data and models are shared
    outputs = ctx.out_dir.parents[1]
    rows, cells = [], []
    base = OmegaConf.to_container(c, resolve=True)
    for g in regimes:
        for seed in seeds:
            for m in methods:
                # train_seed equal to seed is left null, so a seeds=1 grid reuses the plain stages' results
                overrides = {**METHODS[m][1], "regime": g, "train_seed": None if seed == c.seed else seed}
                cfg = OmegaConf.create(base)
                for k, v in overrides.items():
                    OmegaConf.update(cfg, k, v, merge=False)
                planned = plan(CELL_STAGE.get(m, "evaluate"), cfg, outputs)
                ctx.logger.info("cell %s regime %s seed %s: %s", m, g, seed,
                                ", ".join(f"{p.rule.name}={p.status}" for p in planned))
                execute(planned, cfg)
                ev = planned[-1].out_dir
                metrics = json.loads((ev / "metrics.json").read_text())
                cells.append({"method": m, "regime": g, "seed": seed, "overrides": overrides,
                              "evaluate_dir": str(ev), "policy_dir": metrics["policy_dir"],
                              "trials": metrics["trials"], "successes": metrics["successes"]})
                for task, r in metrics["per_task"].items():
                    rows.append({"method": m, "regime": g, "seed": seed, "task": task,
                                 "successes": r["successes"], "trials": r["trials"],
                                 "success_rate": r["success_rate"], "ci95_lo": r["ci95"][0], "ci95_hi": r["ci95"][1],
                                 "evaluate_dir": str(ev), "policy_dir": metrics["policy_dir"]})
    labels = {m: METHODS[m][0] for m in methods}
    write_results_csv(rows, ctx.out_dir / "results.csv")
    bar_plots(rows, methods, labels, regimes, ctx.out_dir)
    write_text_atomic(ctx.out_dir / "report.md", render_report(rows, methods, labels, regimes, cells))
    write_json_atomic(ctx.out_dir / "cells.json", cells)


register(Rule(
    name="ablate", run=run, version="1",
    doc="methods x regimes x seeds (each cell a cached evaluate): results.csv, report.md, bar plots",
    keys=SECTIONS, outputs=("results.csv", "report.md", "cells.json", "success_by_method.png"),
))
