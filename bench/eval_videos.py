"""Evaluation videos of chosen trials: re-run trials of a finished `evaluate` stage with recording on, picked by
their recorded outcome (the first `--successes` successes and `--failures` failures of each task, in seed order).

`evaluate` records only the first initial state of a few tasks, so a method that succeeds on a fifth of its trials
usually has no recorded success. This replays the same trials (same policy, same V, same per-trial noise stream,
same step limits) and writes one agentview | wrist mp4 per trial, a filmstrip of them and a JSON that says, per
trial, whether the replay reproduced the recorded outcome. Writes nothing into the outputs tree.

    python bench/eval_videos.py --outputs /work/quick_outputs --evaluate evaluate/21f78160bc6f \\
        --successes 1 --failures 1 --out docs/results/eval_videos_quick_regime10_novel_igm_oracle
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _bench  # noqa: F401  (puts the checkout on sys.path; offline, headless)
import numpy as np
from omegaconf import OmegaConf

from dreamfoca.artifacts import Evaluation, PolicyArtifact, Pretrain
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.preview import filmstrip
from dreamfoca.eval.rollout import Trial, run_trials
from dreamfoca.eval.trials import write_trial_videos
from dreamfoca.pipeline.config import training_seed
from dreamfoca.sim.env import CAMERAS


def pick(outcomes: dict[tuple[str, int], int], successes: int, failures: int) -> list[tuple[str, int, int]]:
    """(task, seed, recorded success) of the first `successes` successes and `failures` failures of each task."""
    chosen = []
    for task in dict.fromkeys(t for t, _ in outcomes):
        seeds = sorted(s for t, s in outcomes if t == task)
        for want, n in ((1, successes), (0, failures)):
            chosen += [(task, s, want) for s in [s for s in seeds if outcomes[task, s] == want][:n]]
    return chosen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--outputs", type=Path, required=True)
    ap.add_argument("--evaluate", type=Path, required=True, help="an evaluate stage dir, relative to --outputs")
    ap.add_argument("--successes", type=int, default=1, help="successful trials per task to record")
    ap.add_argument("--failures", type=int, default=0, help="failed trials per task to record")
    ap.add_argument("--out", type=Path, required=True, help="a new dir for the mp4s, filmstrip.png, videos.json")
    args = ap.parse_args()
    ev = Evaluation(args.outputs / args.evaluate)
    if not (ev.root / "done.json").exists():
        raise SystemExit(f"{ev.root} is not a finished evaluate stage; run it first")
    c, m = ev.done["config"], ev.metrics
    if "policy" not in c:
        raise SystemExit(f"{ev.root} evaluates a LeRobot peer; this replays our policy's evaluations only")
    chosen = pick(ev.trials(), args.successes, args.failures)
    if not chosen:
        raise SystemExit(f"{ev.root} has no trial with the requested outcomes; ask for --failures instead")
    pre = Pretrain(ev.upstream("pretrain"))
    policy_dir = ev.upstream(m["policy_stage"])
    policy, _ = PolicyArtifact(policy_dir).load(pre.vision_hash)
    trials = [Trial(task, seed) for task, seed, _ in chosen]
    seed = training_seed(OmegaConf.create(c))
    run_trials(policy, pre.vision, trials, m["horizons"], c["sim"]["image_size"], c["policy"]["execute"],
               c["policy"]["flow_steps"], set(range(len(trials))), seed=seed, envs_at_once=len(trials))
    paths = write_trial_videos(trials, args.out)
    title = f"{m['policy_stage']} ({policy_dir.name}) on the {m.get('suite', 'target')} suite, agentview"
    filmstrip([(f"{t.task} seed {t.seed}: {'success' if t.success else 'failure'} in {t.steps} steps",
                np.stack(t.frames[CAMERAS[0]])) for t in trials], args.out / "filmstrip.png", title)
    rows = [{"task": t.task, "seed": t.seed, "recorded_success": bool(want), "replayed_success": t.success,
             "steps": t.steps, "video": p.name} for t, (_, _, want), p in zip(trials, chosen, paths, strict=True)]
    write_json_atomic(args.out / "videos.json", {
        "evaluate_dir": str(args.evaluate), "policy_dir": str(policy_dir.relative_to(args.outputs)),
        "suite": m.get("suite", "target"), "trials": rows,
        "reproduced": sum(r["recorded_success"] == r["replayed_success"] for r in rows)})
    for r in rows:
        print(f"{r['task']:32s} seed {r['seed']}: recorded {int(r['recorded_success'])} replayed "
              f"{int(r['replayed_success'])} ({r['steps']} steps)")


if __name__ == "__main__":
    main()
