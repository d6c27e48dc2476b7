"""Training throughput on the same demos, in one run: our baseline's trainer beside LeRobot ACT's lerobot-train.

    python bench/peer_speed.py [--demos DIR] [--steps 30] [--batch 0] [--profile ""] [--regime 100]

`--demos` is a `demos` stage dir (default: a smoke-profile one built in a temp dir). Both train on the regime's
episodes of its dataset at the same batch. Baseline: the `baseline` stage's loop (train_policy, fm loss) at the
config's policy sizes on V features of the real frames; V is randomly initialised here (step time does not
depend on its weights), and the one-off cost of encoding the dataset with V is reported separately. ACT:
`lerobot-train` exactly as stage `peer` runs it (peer.* sizes).

Two figures per method. Wall samples/s (ACT: from lerobot-train's own logged update + data seconds, first log
interval dropped) depends on whatever else the machine runs. Samples per CPU-second (process CPU time; ACT: the
CPU time of a (warm-up + N)-step run minus that of a warm-up-only run, so start-up cancels) is robust to other
load and is the number to compare (on a shared machine use `--threads 1`: a starved second thread
spin-waits, which inflates CPU time); x the core count it approximates an idle machine's samples/s.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import tempfile
import time
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dreamfoca.artifacts import Demos  # noqa: E402
from dreamfoca.interop.lerobot_train import PeerSpec, parse_update_seconds, train  # noqa: E402
from dreamfoca.pipeline.config import load_config  # noqa: E402
from dreamfoca.policy.configuration import FM, PolicyConfig  # noqa: E402
from dreamfoca.policy.data import load_policy_data  # noqa: E402
from dreamfoca.policy.model import VLA  # noqa: E402
from dreamfoca.policy.recipes import set_state_stats  # noqa: E402
from dreamfoca.policy.train import policy_optimisation, train_policy  # noqa: E402
from dreamfoca.vision.encoder import FrozenVision, VisionConfig  # noqa: E402


def smoke_demos(root: Path) -> Path:
    import stages  # noqa: F401  (registers the rules)
    from dreamfoca.pipeline.cli import main

    assert main(["stage=demos", "profile=smoke", f"outputs={root}"]) == 0
    return next((root / "demos").iterdir())


def children_cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def baseline_seconds_per_step(cfg, data, batch: int, steps: int) -> tuple[float, float, int]:
    """(wall seconds, CPU seconds, parameters) per training step of the baseline's own loop."""
    torch.manual_seed(0)
    model = VLA(PolicyConfig.for_terms(cfg, FM))
    set_state_stats(model, data)
    quiet = lambda _msg: None  # noqa: E731
    train_policy(model, data, policy_optimisation(5, cfg.policy.lr), batch, 0, FM, None, None, log=quiet,
                 desc="baseline warm-up")
    wall, cpu = time.perf_counter(), time.process_time()
    train_policy(model, data, policy_optimisation(steps, cfg.policy.lr), batch, 0, FM, None, None, log=quiet,
                 desc="baseline")
    return ((time.perf_counter() - wall) / steps, (time.process_time() - cpu) / steps,
            sum(p.numel() for p in model.parameters()))


def act_run(cfg, dataset: Path, episodes: list[int], batch: int, steps: int, log_every: int, out: Path
            ) -> tuple[float, str]:
    """One lerobot-train run as stage `peer` makes it: (its CPU seconds, its log)."""
    spec = PeerSpec.from_cfg(cfg, dataset_root=dataset, output_dir=out, episodes=episodes, steps=steps, batch=batch,
                             seed=0, save_freq=steps, log_freq=log_every, wandb_project="", wandb_mode="offline")
    log_path = out.with_suffix(".log")
    cpu = children_cpu_seconds()
    train(spec, log_path)
    return children_cpu_seconds() - cpu, log_path.read_text(errors="replace")


def act_seconds_per_step(cfg, dataset: Path, episodes: list[int], batch: int, steps: int, work: Path) -> dict:
    warm = max(1, steps // 3)
    cpu_warm, _ = act_run(cfg, dataset, episodes, batch, warm, warm, work / "act_warm")
    cpu_full, text = act_run(cfg, dataset, episodes, batch, warm + steps, warm, work / "act_full")
    intervals = parse_update_seconds(text)
    timed = intervals[1:]  # the first interval holds start-up and warm-up steps
    params = re.search(r"num_learnable_params=(\d+)", text)
    return {"seconds_per_step": float(np.mean([u + d for _, u, d in timed])),
            "cpu_seconds_per_step": (cpu_full - cpu_warm) / steps,
            "logged_intervals": [{"step": s, "updt_s": u, "data_s": d} for s, u, d in intervals],
            "parameters": int(params.group(1)) if params else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", type=Path, default=None, help="a demos stage dir (default: build a smoke one)")
    ap.add_argument("--steps", type=int, default=30, help="timed steps per method")
    ap.add_argument("--batch", type=int, default=0, help="default: policy.batch")
    ap.add_argument("--profile", default="", help="config profile for the model sizes (default: default.yaml)")
    ap.add_argument("--regime", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # lerobot-train (a subprocess) gets the same thread count
    cfg, _ = load_config({"profile": args.profile} if args.profile else {})
    batch = args.batch or cfg.policy.batch
    with tempfile.TemporaryDirectory(prefix="peer_speed_") as tmp:
        work = Path(tmp)
        demos = args.demos or smoke_demos(work / "outputs")
        episodes = Demos(demos).regime(args.regime)
        vision = FrozenVision(VisionConfig.from_cfg(cfg)).eval()
        start = time.perf_counter()
        data = load_policy_data(demos / "dataset", vision, "bench-random-v", work / "cache", episodes=episodes)
        encode_seconds = time.perf_counter() - start
        before, cpu_before, base_params = baseline_seconds_per_step(cfg, data, batch, args.steps)
        act = act_seconds_per_step(cfg, demos / "dataset", episodes, batch, args.steps, work)
        after, cpu_after, _ = baseline_seconds_per_step(cfg, data, batch, args.steps)
    base, base_cpu = (before + after) / 2, (cpu_before + cpu_after) / 2
    report = {
        "demos": str(demos), "regime": args.regime, "episodes": len(episodes), "frames": data.frames,
        "batch": batch, "timed_steps": args.steps, "threads": args.threads, "cores": os.cpu_count(),
        "profile": args.profile or "default",
        "baseline": {"samples_per_second": round(batch / base, 1),
                     "samples_per_second_before_after": [round(batch / before, 1), round(batch / after, 1)],
                     "samples_per_cpu_second": round(batch / base_cpu, 1),
                     "parameters": base_params, "v_encode_seconds_once": round(encode_seconds, 1)},
        "act": {"samples_per_second": round(batch / act["seconds_per_step"], 2),
                "samples_per_cpu_second": round(batch / act["cpu_seconds_per_step"], 2), **act},
        "baseline_over_act_wall": round(act["seconds_per_step"] / base, 1),
        "baseline_over_act_cpu": round(act["cpu_seconds_per_step"] / base_cpu, 1),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
