"""A config variant against the current config, cell by cell: closed-loop success of each method's ablation cell
with and without the variant's overrides, and their paired difference on the same trials (plus the variant
against the current config's `--against` methods, the baseline by default). `--common` overrides apply to both
sides. The bootstrap interval counts trial noise only, so each difference also reports the sd of its per-seed
values and the training seeds a 3-point difference would need (`dreamfoca.eval.paired.seeds_needed`).

It reads cells that are built and builds nothing: run the variant's cells first, e.g.
`runner.py stage=ablate profile=quick regime=10 ablate.methods=[foca_dg,igm] worldmodel.motion_weight=3`.
A cell not built yet is listed as such.

    python bench/variant_paired.py --outputs /work/quick_outputs --profile quick --regime 10 --seeds 1 \\
        --methods foca_dg,igm --out docs/results/variant.json worldmodel.motion_weight=3
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import _bench
from omegaconf import OmegaConf

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.artifacts import Evaluation
from dreamfoca.atomic import write_json_atomic
from dreamfoca.eval.paired import Trials, paired_difference, seeds_needed
from dreamfoca.pipeline.config import training_seed
from stages.ablate import cell


def _trials(evaluate_dirs: dict[int, Path]) -> Trials | None:
    """(seed, task, initial state) -> success over the seeds' evaluations; None unless every one is built."""
    if not all((d / "done.json").exists() for d in evaluate_dirs.values()):
        return None
    return {k: v for seed, d in evaluate_dirs.items() for k, v in Evaluation(d).seeded_trials(seed).items()}


def _success(t: Trials) -> dict:
    """Success over every trial, per seed, and the sample std (ddof = 1) of the per-seed values, in points."""
    per: dict[int, list[int]] = {}
    for (seed, *_), v in t.items():
        per.setdefault(seed, []).append(v)
    seeds = [100 * sum(v) / len(v) for v in per.values()]
    return {"mean": round(100 * sum(t.values()) / len(t), 1),
            "per_seed": {str(s): round(x, 1) for s, x in zip(per, seeds, strict=True)},
            "sd_over_seeds": round(statistics.stdev(seeds), 1) if len(seeds) > 1 else None}


def _paired(a: Trials | None, b: Trials | None) -> dict | None:
    if a is None or b is None:
        return None
    p = paired_difference(a, b)
    # the interval counts trial noise only; the seed-to-seed spread of a retrained pair shows in these two
    between = None if math.isnan(p.between_var) else round(100 * math.sqrt(p.between_var), 1)
    return {"diff_points": round(100 * p.diff, 1), "ci95_points": [round(100 * p.lo, 1), round(100 * p.hi, 1)],
            "verdict": p.verdict, "per_seed_points": {str(k): round(100 * v, 1) for k, v in p.per_seed.items()},
            "trials": p.trials, "per_seed_sd_points": between,
            "seeds_for_3_points": seeds_needed(p, 0.03, p.trials_per_task, p.tasks)}


def main() -> None:
    ap = _bench.tree_parser(__doc__, seeds=True)
    ap.add_argument("--methods", default="foca_dg,igm")
    ap.add_argument("--common", action="append", default=[], metavar="KEY=VALUE",
                    help="an override of both the current config and the variant (repeatable), e.g. the suite "
                         "that both pretrain on")
    ap.add_argument("--against", default="baseline",
                    help="comma-separated methods of the current config each variant cell is also paired with, e.g. "
                         "baseline,foca_imp")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("variant", nargs="+", help="the variant's key=value overrides")
    args = ap.parse_args()
    c, given = _bench.bench_config(args.common, profile=args.profile, regime=args.regime)
    common = {k: v for k, v in given.items() if k not in ("profile", "regime")}
    varied, merged = _bench.bench_config(args.variant, **given)  # checks the variant's keys, types its values
    variant = {k: OmegaConf.select(varied, k) for k in merged if k not in given}
    seeds = [training_seed(c) + k for k in range(args.seeds)]

    def dirs(method: str, extra: dict) -> dict[int, Path]:
        return {s: cell(c, method, args.regime, s, args.outputs, extra)[2][-1].out_dir for s in seeds}

    def rel(d: dict[int, Path]) -> dict[str, str]:
        return {str(s): str(p.relative_to(args.outputs)) + ("" if (p / "done.json").exists() else " (not built)")
                for s, p in d.items()}

    result: dict = {"profile": args.profile, "regime": args.regime, "seeds": seeds, "common": common,
                    "variant": variant, "methods": {}}
    against: dict[str, Trials | None] = {}
    for b in args.against.split(","):
        d = dirs(b, {})
        against[b] = _trials(d)
        result[b] = {"evaluate_dirs": rel(d)}
        if against[b] is not None:
            result[b]["success"] = round(100 * sum(against[b].values()) / len(against[b]), 1)
    for m in args.methods.split(","):
        ref, var = dirs(m, {}), dirs(m, variant)
        ref_t, var_t = _trials(ref), _trials(var)
        result["methods"][m] = {
            "evaluate_dirs": {"current": rel(ref), "variant": rel(var)},
            "success": {name: round(100 * sum(t.values()) / len(t), 1)
                        for name, t in (("current", ref_t), ("variant", var_t)) if t is not None},
            "success_by_seed": {name: _success(t) for name, t in (("current", ref_t), ("variant", var_t))
                                if t is not None},
            "variant_minus_current": _paired(var_t, ref_t),
            **{f"variant_minus_{b}": _paired(var_t, t) for b, t in against.items()},
        }
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
