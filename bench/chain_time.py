"""How long a built chain of stages took: each planned stage's own `done.json` seconds, and their sum.

It reads stages that are built and builds nothing. `seconds` is the attempt that finished a stage;
`build_seconds` adds its interrupted attempts (`dag.build_seconds`), the cost of a build that resumed from a
resume state, an overcount for one that restarted from nothing. The seconds are whatever the build met, so time
a chain on a quiet machine (nothing else on the cores) for a figure worth reporting; `finished` shows when each ran.

    python bench/chain_time.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --stages pretrain,pretrain_video,finetune_video,synthesize --out docs/results/chain.json [key=value ...]
"""

from __future__ import annotations

import json
from pathlib import Path

import _bench
from omegaconf import DictConfig

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.atomic import write_json_atomic
from dreamfoca.pipeline.dag import build_seconds, done_record, plan


def chain_seconds(outputs: Path, target: str, names: list[str], cfg: DictConfig) -> dict:
    """{stage: {dir, seconds, build_seconds, finished}} for `names` in `target`'s plan, plus the totals; a stage
    that is not built yet stops with its directory named."""
    planned = {p.rule.name: p for p in plan(target, cfg, outputs)}
    missing = [n for n in names if n not in planned]
    if missing:
        raise SystemExit(f"not in the plan of stage={target}: {', '.join(missing)}")
    rows = {}
    for name in names:
        p = planned[name]
        if p.needs_run:
            raise SystemExit(f"not built yet: {p.out_dir}; run runner.py stage={name} with the same overrides")
        record = done_record(p.out_dir)
        rows[name] = {"dir": str(p.out_dir.relative_to(outputs)), "seconds": record["seconds"],
                      "build_seconds": build_seconds(p.out_dir), "finished": record["finished"]}
    total = sum(r["seconds"] for r in rows.values())
    return {"stages": rows, "total_seconds": round(total, 1), "total_minutes": round(total / 60, 1),
            "total_build_seconds": round(sum(r["build_seconds"] for r in rows.values()), 1)}


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.set_defaults(regime=None)  # the profile's own regime unless given
    ap.add_argument("--stages", required=True, help="comma-separated stage names, upstream of --target or it")
    ap.add_argument("--target", default="synthesize", help="the stage whose plan names the dirs")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    cfg, _ = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    chain = chain_seconds(args.outputs, args.target, args.stages.split(","), cfg)
    result = {"profile": args.profile, "regime": args.regime, "overrides": args.overrides, **chain}
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
