"""Every stage hash the pipeline would plan, for a refactor that must not re-key results.

Plans `ablate` (every method of METHODS x regimes 10 / 40 / 100 x 2 training seeds) under the smoke, quick and
default profiles, with policy.init=scratch, plus a play-suite evaluate, and writes {plan: {stage: hash}}.
`--against REF.json` compares with a file written by another checkout (e.g. `git worktree add` of the commit
before the change) and lists every (plan, stage) whose hash moved.

    python bench/plan_hashes.py before.json            # in the old checkout
    python bench/plan_hashes.py after.json --against before.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import stages  # noqa: E402, F401  (registers the rules)
from dreamfoca.pipeline import dag  # noqa: E402
from dreamfoca.pipeline.config import load_config  # noqa: E402
from stages.ablate import METHODS, grid  # noqa: E402

NOWHERE = Path("/nonexistent-outputs")  # planning only: nothing is read or written
VARIANTS = {"": {}, "scratch": {"policy.init": "scratch"},
            "play": {"stage": "evaluate", "evaluate.suite": "play", "evaluate.policy": "pretrain_policy"}}


def plans() -> dict[str, dict[str, str]]:
    out = {}
    for profile in ("smoke", "quick", ""):
        for variant, extra in VARIANTS.items():
            args = {"profile": profile, "seeds": "2", "ablate.regimes": "[10,40,100]",
                    "ablate.methods": "[" + ",".join(METHODS) + "]", **extra}
            target = args.pop("stage", "ablate")
            cfg, _ = load_config(dict(args))
            key = f"{profile or 'default'}|{variant}"
            out[key] = {p.rule.name: p.hash for p in dag.plan(target, cfg, NOWHERE)}
            if target == "ablate":
                for m, g, seed, _, _, planned in grid(cfg, NOWHERE):
                    out[f"{key}|{m}|{g}|{seed}"] = {p.rule.name: p.hash for p in planned}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--against", type=Path, default=None)
    args = ap.parse_args()
    got = plans()
    args.out.write_text(json.dumps(got, indent=0, sort_keys=True))
    print(f"{len(got)} plans, {sum(len(v) for v in got.values())} stage hashes -> {args.out}")
    if args.against is not None:
        ref = json.loads(args.against.read_text())
        moved = sorted({(p, s) for p in ref.keys() | got.keys() for s in ref.get(p, {}).keys() | got.get(p, {}).keys()
                        if ref.get(p, {}).get(s) != got.get(p, {}).get(s)})
        print(f"{len(moved)} (plan, stage) hashes differ from {args.against}")
        for p, s in moved[:50]:
            print(f"  {p}: {s}")
        sys.exit(1 if moved else 0)


if __name__ == "__main__":
    main()
