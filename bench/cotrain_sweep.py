"""Phase 2's synthetic share swept for the co-training arm: closed-loop success of `foca_cotrain` (and its oracle
twin) at each `phase2.synthetic_fraction`, per training seed, with the paired difference against fraction 0
(= FOCA(D.G.)) on the same trials.

Every point is an ordinary ablation cell (the `foca_cotrain` recipe with the fraction on top), planned and built
in `--outputs` like the grid's own, so a point the grid already has is reused and an interrupted sweep resumes.

    python bench/cotrain_sweep.py --outputs /work/quick_outputs --profile quick --regime 10 --seeds 1 \\
        --fractions 0,0.1,0.25,0.5 --sources worldmodel,oracle --executor ray \\
        --out docs/results/cotrain_sweep_quick_regime10.json
"""

from __future__ import annotations

import json
from pathlib import Path

import _bench

from dreamfoca.artifacts import Evaluation
from dreamfoca.atomic import write_json_atomic
from dreamfoca.eval.paired import paired_difference
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.executor import Cell, run_cells
from stages.ablate import cell

METHOD = "foca_cotrain"


def main() -> None:
    ap = _bench.tree_parser(__doc__, seeds=True)
    ap.add_argument("--fractions", default="0,0.1,0.25,0.5")
    ap.add_argument("--sources", default="worldmodel,oracle", help="synthesize.source values")
    ap.add_argument("--executor", default="local", choices=["local", "ray"])
    ap.add_argument("--threads", type=int, default=None, help="torch threads of the local executor (default: torch's)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    pairs = {k: v for k, v in pairs.items() if k not in ("profile", "regime")}  # the script's own overrides
    fractions = [float(f) for f in args.fractions.split(",")]
    if 0.0 not in fractions:
        fractions.insert(0, 0.0)  # the reference every other point is paired with
    seeds = [training_seed(c) + k for k in range(args.seeds)]
    points = [(s, f, seed, *cell(c, METHOD, args.regime, seed, args.outputs,
                                 {"phase2.synthetic_fraction": f, "synthesize.source": s}))
              for s in args.sources.split(",") for f in fractions for seed in seeds]
    run_cells([Cell(f"{METHOD} {s} fraction {f} seed {seed}", planned[-1].rule.name, cfg, planned)
               for s, f, seed, _, cfg, planned in points], args.executor, print, register="stages")
    result: dict = {"method": METHOD, "profile": args.profile, "regime": args.regime, "seeds": seeds,
                    "overrides": pairs, "sources": {}}
    for source in args.sources.split(","):
        trials: dict[float, dict] = {}
        rows = []
        for s, f, seed, _, _, planned in points:
            if s != source:
                continue
            ev_dir = planned[-1].out_dir
            ev = Evaluation(ev_dir)
            trials.setdefault(f, {}).update(ev.seeded_trials(seed))
            rows.append({"fraction": f, "seed": seed, "successes": ev.metrics["successes"],
                         "trials": ev.metrics["trials"], "evaluate_dir": str(ev_dir.relative_to(args.outputs))})
        summary = {}
        for f in fractions:
            ok = [r["successes"] / r["trials"] for r in rows if r["fraction"] == f]
            entry = {"success": sum(ok) / len(ok)}
            if f != 0.0:
                p = paired_difference(trials[f], trials[0.0])
                entry |= {"minus_fraction_0": p.diff, "ci95": [p.lo, p.hi], "verdict": p.verdict,
                          "per_seed": {str(k): v for k, v in p.per_seed.items()}}
            summary[str(f)] = entry
        best = max(fractions, key=lambda f: summary[str(f)]["success"])
        result["sources"][source] = {"cells": rows, "by_fraction": summary, "best_fraction": best}
    write_json_atomic(args.out, result)
    print(json.dumps({s: r["by_fraction"] for s, r in result["sources"].items()}, indent=1))


if __name__ == "__main__":
    main()
