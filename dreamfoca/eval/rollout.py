"""Closed-loop evaluation: many simulators stepped in lockstep, one batched policy call for all of them.

Every env that has run out of planned actions is observed, encoded by the frozen V and given a fresh
action chunk in the same policy call; the first `execute` actions of the chunk are applied before
re-planning (receding horizon). An episode ends on success or at its task's step limit.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from dreamfoca.policy.model import VLA
from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.vision.encoder import FrozenVision, to_tensor


@dataclass
class Trial:
    task: str
    seed: int
    success: bool = False
    steps: int = 0
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)  # only for recorded trials


def observe(vision: FrozenVision, observations: list[dict]) -> tuple[torch.Tensor, torch.Tensor]:
    """V grids (B, views, C, h, w) and states (B, 4) for a list of env observations."""
    grids = torch.stack([vision.encode(to_tensor(np.stack([o["pixels"][c] for o in observations])))
                         for c in CAMERAS], dim=1)
    state = torch.from_numpy(np.stack([o["agent_pos"] for o in observations]))
    return grids, state


# (trial indices, their observations, their instructions) -> (B, n, action_dim) actions, all n executed
Planner = Callable[[list[int], list[dict], list[str]], np.ndarray]


def run_trials(policy: VLA, vision: FrozenVision, trials: list[Trial], horizons: dict[str, int], image_size: int,
               execute: int, flow_steps: int, record: set[int], seed: int = 0, envs_at_once: int = 50,
               log: Callable[[str], None] | None = None, device: str = "cpu") -> list[Trial]:
    """Our VLA through `run_lockstep`: V encodes the observations, `execute` actions of each chunk run. The
    policy computes on `device`; the per-trial noise is drawn on the CPU, so a trial's actions are the same
    draws on every device."""
    policy.to(device)
    # one noise stream per trial: a trial's actions do not depend on which others share its policy batch
    gens = [torch.Generator().manual_seed(seed * 1_000_003 + t.seed * 1009 + zlib.crc32(t.task.encode()) % 1009)
            for t in trials]

    def plan(need: list[int], observations: list[dict], instructions: list[str]) -> np.ndarray:
        grids, state = observe(vision, observations)
        shape = (policy.cfg.chunk, policy.cfg.action_dim)
        noise = torch.stack([torch.randn(shape, generator=gens[i]) for i in need])
        chunks = policy.sample_actions(grids.to(device), instructions, state.to(device), steps=flow_steps,
                                       noise=noise).cpu().numpy()
        return chunks[:, :execute]

    return run_lockstep(plan, trials, horizons, image_size, record, envs_at_once, log, desc="evaluate")


def run_lockstep(planner: Planner, trials: list[Trial], horizons: dict[str, int], image_size: int,
                 record: set[int], envs_at_once: int = 50, log: Callable[[str], None] | None = None,
                 desc: str = "evaluate") -> list[Trial]:
    """Run every trial (in waves of `envs_at_once`); trials whose index is in `record` keep their frames.

    Any chunking policy (ours, a LeRobot peer) runs through this one loop, so their success rates are
    comparable cell for cell. Waves interleave tasks (seed-major order) and simulators are pooled per task,
    so each MuJoCo renderer (~0.15 s to create) is built once per pool slot rather than once per trial.
    """
    order = sorted(range(len(trials)), key=lambda i: (trials[i].seed, i))
    pool: dict[str, list[TabletopEnv]] = {}
    bar = tqdm(total=len(trials), desc=desc)
    for lo in range(0, len(order), envs_at_once):
        wave = order[lo:lo + envs_at_once]
        envs: dict[int, TabletopEnv] = {}
        for i in wave:
            free = pool.setdefault(trials[i].task, [])
            envs[i] = free.pop() if free else TabletopEnv(trials[i].task, image_size=image_size,
                                                          max_steps=horizons[trials[i].task])
        obs: dict[int, dict | None] = {i: envs[i].reset(seed=trials[i].seed)[0] for i in wave}
        plans: dict[int, list[np.ndarray]] = {i: [] for i in wave}
        active = set(wave)
        for i in wave:
            if i in record:
                trials[i].frames = {c: [obs[i]["pixels"][c]] for c in CAMERAS}
        while active:
            need = sorted(i for i in active if not plans[i])
            if need:
                for i in need:
                    if obs[i] is None:
                        obs[i] = envs[i].observe()
                chunks = planner(need, [obs[i] for i in need], [envs[i].task_description() for i in need])
                for j, i in enumerate(need):
                    plans[i] = list(chunks[j])
            for i in sorted(active):
                success, truncated = envs[i].advance(plans[i].pop(0))
                obs[i] = envs[i].observe() if i in record else None  # others render only to re-plan
                trials[i].steps += 1
                if i in record:
                    for c in CAMERAS:
                        trials[i].frames[c].append(obs[i]["pixels"][c])
                if success or truncated:
                    trials[i].success = bool(success)
                    active.discard(i)
                    bar.update(1)
        for i, env in envs.items():
            pool[trials[i].task].append(env)
        if log:
            done = [trials[i] for i in order[: lo + len(wave)]]
            log(f"{desc}: {len(done)}/{len(trials)} trials, success so far "
                f"{np.mean([t.success for t in done]):.3f}")
    for envs_of_task in pool.values():
        for env in envs_of_task:
            env.close()
    bar.close()
    return trials
