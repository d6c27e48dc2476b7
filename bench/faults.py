"""Fault-injection campaign: SIGKILL the runner at random points, rerun, and compare with an uninterrupted run.

    python bench/faults.py [--kills 10] [--seed 0] [--targets demos synthesize baseline ablate] [--work DIR]
                           [--out docs/results/faults_smoke.json]

1. Reference: `runner.py stage=ablate profile=smoke` uninterrupted in `<work>/reference` (it builds every stage the
   targets need); each stage's `done.json` seconds give the work a target still has to do.
2. Campaign, in `<work>/faults`, target by target (each reuses what the previous ones finished): launch
   `runner.py stage=TARGET profile=smoke`, wait until it starts its first stage, then SIGKILL its whole process
   group after a random delay (seeded) drawn over the next 2 / (kills left) share of the stage work still
   missing, until `--kills` kills (a target whose caches let a rerun finish first is rebuilt: the stage dirs it
   made are removed, up to 3 times); after every kill check that no stage dir
   without `done.json` is planned as done and that every dir with one holds all its declared outputs. Then one
   last uninterrupted run finishes the target.
3. Comparison, stage dir by stage dir (same hashes in both trees): every file bitwise, except the per-run logs and
   timings (log.txt, done.json, train_log.txt) and the JSON files whose only differences are timing fields
   (keys ending in `seconds` / `_s` / `finished`); `.pt` checkpoints compare tensor by tensor (final weights).
   A file that differs is listed by path.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SKIP = {"log.txt", "done.json", "train_log.txt"}
TIMING = ("seconds", "_s", "per_second", "finished", "started", "elapsed")
COMPUTE = "\n## Compute"  # report.md's section of wall times from done.json: per run by nature


def run_args(target: str, outputs: Path, *extra: str) -> list[str]:
    return [sys.executable, str(REPO / "runner.py"), f"stage={target}", "profile=smoke", f"outputs={outputs}", *extra]


def launch(target: str, outputs: Path, log: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    return subprocess.Popen(run_args(target, outputs), cwd=REPO, stdout=log.open("a"), stderr=subprocess.STDOUT,
                            env=env, start_new_session=True)  # its own process group: workers die with it


def wait_for_first_stage(proc: subprocess.Popen, log: Path, offset: int, timeout: float = 300.0) -> float:
    """Seconds until the runner logs its first `run <stage>` line (its imports and planning), or until it exits."""
    t0 = time.time()
    while time.time() - t0 < timeout and proc.poll() is None:
        with open(log, "rb") as f:
            f.seek(offset)
            if b" dreamfoca run " in f.read():
                break
        time.sleep(0.05)
    return time.time() - t0


def plan(target: str, outputs: Path) -> list[tuple[str, str, Path]]:
    """(status, stage, dir) of the target's plan, from the runner's own dry run."""
    out = subprocess.run(run_args(target, outputs, "dry_run=true"), cwd=REPO, capture_output=True, text=True,
                         check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}).stdout
    rows = []
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] in ("done", "missing", "stale", "forced"):
            rows.append((parts[0], parts[1], Path(parts[2])))
    return rows


def declared_outputs() -> dict[str, tuple[str, ...]]:
    sys.path.insert(0, str(REPO))
    import stages  # noqa: F401  (registers the rules)
    from dreamfoca.pipeline.dag import RULES

    return {name: rule.outputs for name, rule in RULES.items()}


def check_invariants(target: str, outputs: Path, outputs_of: dict[str, tuple[str, ...]]) -> list[str]:
    """Violations after a kill: a dir without done.json planned as done, a done dir missing a declared output."""
    bad = []
    for status, _, d in plan(target, outputs):
        if status == "done" and not (d / "done.json").exists():
            bad.append(f"{d} planned done without done.json")
    for done in outputs.glob("*/*/done.json"):
        stage = done.parent.parent.name
        missing = [o for o in outputs_of.get(stage, ()) if not (done.parent / o).exists()]
        if missing:
            bad.append(f"{done.parent} has done.json but lacks {missing}")
    return bad


def _strip_timing(obj):
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if not any(k.endswith(t) for t in TIMING)}
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    return obj


def _same_pt(a: Path, b: Path) -> bool:
    import torch

    def flat(obj, prefix=""):
        if isinstance(obj, torch.Tensor):
            yield prefix, obj
        elif isinstance(obj, dict):
            for k, v in obj.items():
                yield from flat(v, f"{prefix}/{k}")
        elif isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                yield from flat(v, f"{prefix}/{i}")
        else:
            yield prefix, obj

    x = dict(flat(torch.load(a, map_location="cpu", weights_only=False)))
    y = dict(flat(torch.load(b, map_location="cpu", weights_only=False)))
    if x.keys() != y.keys():
        return False
    for k in x:
        u, v = x[k], y[k]
        if isinstance(u, torch.Tensor):
            if not (isinstance(v, torch.Tensor) and u.shape == v.shape and torch.equal(u, v)):
                return False
        elif any(k.endswith(t) for t in TIMING):
            continue
        elif u != v and not (isinstance(u, float) and np.isnan(u) and np.isnan(v)):
            return False
    return True


def _text(path: Path, root: Path) -> str:
    """A text output with its tree's root written as OUTPUTS (a stage records its inputs' absolute dirs)."""
    return path.read_text().replace(str(root.resolve()), "OUTPUTS").replace(str(root), "OUTPUTS")


def compare(ref: Path, got: Path) -> dict:
    """Per stage dir present in both trees: files compared, identical, and the paths that differ. Text outputs
    compare with each tree's root replaced (the two trees live in different folders)."""
    checked, differ, missing = 0, [], []
    for done in sorted(ref.glob("*/*/done.json")):
        rel_dir = done.parent.relative_to(ref)
        other = got / rel_dir
        if not (other / "done.json").exists():
            missing.append(str(rel_dir))
            continue
        for f in sorted(p for p in done.parent.rglob("*") if p.is_file()):
            rel = f.relative_to(ref)
            if f.name in SKIP or "_cache" in rel.parts:
                continue
            g = got / rel
            checked += 1
            if not g.exists():
                differ.append(f"{rel} (missing)")
            elif f.read_bytes() == g.read_bytes():
                continue
            elif f.suffix in (".csv", ".md", ".jsonl") and _text(f, ref).split(COMPUTE)[0] == \
                    _text(g, got).split(COMPUTE)[0]:
                continue
            elif f.suffix == ".json" and _strip_timing(json.loads(_text(f, ref))) == \
                    _strip_timing(json.loads(_text(g, got))):
                continue
            elif f.suffix == ".pt" and _same_pt(f, g):
                continue
            else:
                differ.append(str(rel))
        extra = {p.relative_to(got) for p in other.rglob("*") if p.is_file()} - \
            {p.relative_to(ref) for p in done.parent.rglob("*") if p.is_file()}
        differ += [f"{e} (extra)" for e in sorted(map(str, extra))]
    return {"files_compared": checked, "files_differing": differ, "stages_missing": missing}


def stage_seconds(outputs: Path) -> dict[str, float]:
    return {str(d.parent.relative_to(outputs)): json.loads(d.read_text())["seconds"]
            for d in outputs.glob("*/*/done.json")}


def _verdict(result: dict) -> None:
    """Kills survived: all of them when every invariant held, every final run succeeded and nothing differs."""
    result["kills_total"] = sum(t["kills"] for t in result["targets"].values())
    result["survived"] = result["kills_total"] if (
        not result["comparison"]["files_differing"] and not result["comparison"]["stages_missing"]
        and all(not t["invariant_violations"] and t["final_rc"] == 0 for t in result["targets"].values())) else 0
    print(json.dumps(result["comparison"], indent=1))
    print(f"kills {result['kills_total']}, survived {result['survived']}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--targets", nargs="+", default=["demos", "synthesize", "baseline", "ablate"])
    ap.add_argument("--work", type=Path, default=Path("/tmp/dreamfoca_faults"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--compare-only", type=Path, default=None,
                    help="a result JSON of an earlier campaign in --work: redo only its comparison")
    args = ap.parse_args()
    if args.compare_only:
        result = json.loads(args.compare_only.read_text())
        result["comparison"] = compare(args.work / "reference", args.work / "faults")
        _verdict(result)
        (args.out or args.compare_only).write_text(json.dumps(result, indent=2) + "\n")
        return
    rng = np.random.default_rng(args.seed)
    ref, faults = args.work / "reference", args.work / "faults"
    if faults.exists():
        shutil.rmtree(faults)
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if not any(ref.glob("ablate/*/done.json")):
        subprocess.run(run_args("ablate", ref), cwd=REPO, check=True, stdout=(args.work / "reference.log").open("w"),
                       stderr=subprocess.STDOUT, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    reference_s = round(time.time() - t0, 1)
    seconds = stage_seconds(ref)
    outputs_of = declared_outputs()
    log = args.work / "faults.log"
    result = {"seed": args.seed, "kills_per_target": args.kills, "reference_seconds": reference_s, "targets": {}}
    for target in args.targets:
        kills, violations, delays, rebuilds = 0, [], [], 0
        before = {d.parent for d in faults.glob("*/*/done.json")}
        for _ in range(4 * args.kills):
            if kills >= args.kills:
                break
            todo = [d for status, _, d in plan(target, faults) if status != "done"]
            if not todo:
                if rebuilds == 3:
                    break
                # finished before enough kills: remove what this target built (the bench's own tree) and go on
                # killing a fresh build of it; the last build is the one compared with the reference
                for d in {d.parent for d in faults.glob("*/*/done.json")} - before:
                    shutil.rmtree(d)
                rebuilds += 1
                continue
            work = sum(seconds.get(str(d.relative_to(faults)), 5.0) for d in todo)
            # a kill point in the next share of the remaining stage work, counted from the first stage's start,
            # so the kills spread over the whole run; a run that the cached work lets finish first completes
            delay = float(rng.uniform(0.0, 2.0 * work / (args.kills - kills)))
            offset = log.stat().st_size if log.exists() else 0
            proc = launch(target, faults, log)
            startup = wait_for_first_stage(proc, log, offset)
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                kills += 1
                delays.append(round(startup + delay, 1))
            violations += check_invariants(target, faults, outputs_of)
        final = launch(target, faults, log)
        rc = final.wait()
        result["targets"][target] = {"kills": kills, "kill_delays_s": delays, "rebuilds": rebuilds,
                                     "invariant_violations": violations,
                                     "final_rc": rc}
        print(json.dumps({target: result["targets"][target]}), flush=True)
    result["comparison"] = compare(ref, faults)
    result["campaign_seconds"] = round(time.time() - t0 - reference_s, 1)
    _verdict(result)
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
