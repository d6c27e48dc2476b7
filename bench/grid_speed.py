"""Wall time of an ablation's cells: the local executor (1 cell x all threads, in sequence) against Ray (cells x 1
thread in parallel), in one run on the same machine.

1. Builds the grid's shared upstream once in `<work>/upstream` (or copies `--upstream DIR`, a finished outputs
   tree of the same profile: read only).
2. For each executor: a fresh copy of the upstream, then `runner.py stage=ablate ... ablate.executor=X` timed;
   the cells' own stages (policy training, evaluation) are all that run.
3. Writes the seconds, their ratio and the cells to `--out` (JSON); without `--upstream`, also the ablation from
   nothing on Ray (the upstream build plus the Ray cells).

    python bench/grid_speed.py --profile quick --regime 10 --out docs/results/grid_speed_quick.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _bench import REPO

METHODS = "[baseline,igm,foca_imp,foca_dg,foca_full]"
CELL_STAGES = ("baseline", "foca", "phase1", "phase2", "idm", "igm", "evaluate", "peer")  # built per cell
PER_GRID = CELL_STAGES + ("ablate",)  # what a copied upstream must not hold: the cells and the grid's report


def runner(outputs: Path, *args: str) -> float:
    """Wall seconds of one `runner.py` call (its output goes to `<outputs>.log`)."""
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    start = time.perf_counter()
    with open(f"{outputs}.log", "a") as log:
        subprocess.run([sys.executable, str(REPO / "runner.py"), *args, f"outputs={outputs}"], env=env, check=True,
                       stdout=log, stderr=subprocess.STDOUT)
    return time.perf_counter() - start


def cell_stage_seconds(outputs: Path) -> dict[str, float]:
    """`kind/hash` -> the seconds in `done.json` of every cell stage built in `outputs`: where the executors differ."""
    return {f"{d.parent.parent.name}/{d.parent.name}": json.loads(d.read_text())["seconds"]
            for d in sorted(outputs.glob("*/*/done.json")) if d.parent.parent.name in CELL_STAGES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--regime", type=int, default=10)
    ap.add_argument("--methods", default=METHODS)
    ap.add_argument("--upstream", type=Path, default=None, help="a finished outputs tree to copy (not modified)")
    ap.add_argument("--work", type=Path, default=None, help="where the copies go (default: a new temp dir)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="grid_speed_", dir=args.work))
    grid = ["stage=ablate", f"profile={args.profile}", f"regime={args.regime}", "seeds=1",
            f"ablate.methods={args.methods}"]
    upstream = work / "upstream"
    if args.upstream is not None:
        shutil.copytree(args.upstream, upstream, ignore=shutil.ignore_patterns("_locks", *PER_GRID))
    # the shared stages (and nothing of the cells): synthesize pulls play, V, demos, annotate, the video models
    upstream_seconds = runner(upstream, "stage=synthesize", f"profile={args.profile}", f"regime={args.regime}")
    from dreamfoca.pipeline.config import load_config

    if load_config({"profile": args.profile})[0].policy.init == "pretrained":  # the base VLA every cell adapts
        upstream_seconds += runner(upstream, "stage=pretrain_policy", f"profile={args.profile}")
    result = {"profile": args.profile, "regime": args.regime, "methods": args.methods, "cpus": os.cpu_count(),
              "upstream_seconds": round(upstream_seconds, 1)}
    for name, extra in (("local_2_threads", ["threads=2"]),
                        ("ray_1_thread_cells", ["ablate.executor=ray", "ablate.cpus_per_cell=1"])):
        outputs = work / name
        shutil.copytree(upstream, outputs, ignore=shutil.ignore_patterns("_locks"))
        result[f"{name}_seconds"] = round(runner(outputs, *grid, *extra), 1)
        result[f"{name}_stage_seconds"] = cell_stage_seconds(outputs)
        print(name, result[f"{name}_seconds"], "s", flush=True)
    result["speedup_ray_over_local"] = round(result["local_2_threads_seconds"] / result["ray_1_thread_cells_seconds"],
                                             3)
    if args.upstream is None:  # built from nothing: the upstream call then the Ray call are the user's whole ablation
        result["from_nothing_ray_seconds"] = round(upstream_seconds + result["ray_1_thread_cells_seconds"], 1)
    result["command"] = "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]])
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
