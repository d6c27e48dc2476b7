"""Env overhead vs bare MuJoCo, and demo throughput, measured in one run.

    python bench/env_speed.py [--steps 400] [--task object_red_plate]

Prints env steps/s with both cameras rendering, the same work done bare (mj_step substeps + two renders),
their ratio (target <= 1.5), expert demos/s with interaction boxes, and dataset write speed.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dreamfoca.data.lerobot_io import write_dataset  # noqa: E402
from dreamfoca.data.recording import record_episode  # noqa: E402
from dreamfoca.sim.env import CAMERAS, TabletopEnv  # noqa: E402


def time_env(env: TabletopEnv, steps: int, rng: np.random.Generator) -> float:
    env.reset(seed=0)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return time.perf_counter() - start


def time_bare(env: TabletopEnv, steps: int) -> float:
    """The irreducible work of one env step: the physics substeps and one render per camera."""
    model, data, renderer = env.model, env.data, env.renderer
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=env.n_substeps)
        for cam in CAMERAS:
            renderer.update_scene(data, camera=cam)
            renderer.render()
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--task", default="object_red_plate")
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    env = TabletopEnv(args.task)
    time_env(env, 20, rng), time_bare(env, 20)  # warm up the GL context and caches
    env_t, bare_t = [], []
    for _ in range(args.repeats):  # interleaved, so machine noise hits both alike
        env_t.append(time_env(env, args.steps, rng))
        bare_t.append(time_bare(env, args.steps))
    env_s, bare_s = min(env_t), min(bare_t)
    start = time.perf_counter()
    episodes = [record_episode(env, seed) for seed in range(args.demos)]
    record_s = time.perf_counter() - start
    frames = sum(len(e) for e in episodes)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        write_dataset(episodes, Path(tmp) / "ds", env.image_size)
        write_s = time.perf_counter() - start
    result = {
        "task": args.task, "image_size": env.image_size, "substeps": env.n_substeps,
        "env_steps_per_s": round(args.steps / env_s, 1),
        "bare_steps_per_s": round(args.steps / bare_s, 1),
        "env_over_bare_ratio": round(env_s / bare_s, 3),
        "demos_per_s_recording_with_boxes": round(args.demos / record_s, 2),
        "recorded_frames_per_s": round(frames / record_s, 1),
        "dataset_write_episodes_per_s": round(args.demos / write_s, 2),
        "demo_success": float(np.mean([e.success for e in episodes])),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
