"""Closed-loop evaluation: many simulators stepped in lockstep, one batched policy call for all of them.

Every env that has run out of planned actions is observed, encoded by the frozen V and given a fresh
action chunk in the same policy call; the first `execute` actions of the chunk are applied before
re-planning (receding horizon). An episode ends on success or at its task's step limit.
"""

from __future__ import annotations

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


def run_trials(policy: VLA, vision: FrozenVision, trials: list[Trial], horizons: dict[str, int], image_size: int,
               execute: int, flow_steps: int, record: set[int], seed: int = 0, envs_at_once: int = 50,
               log: Callable[[str], None] | None = None) -> list[Trial]:
    """Run every trial (in waves of `envs_at_once`); trials whose index is in `record` keep their frames."""
    gen = torch.Generator().manual_seed(seed)
    bar = tqdm(total=len(trials), desc="evaluate")
    for lo in range(0, len(trials), envs_at_once):
        wave = list(range(lo, min(lo + envs_at_once, len(trials))))
        envs = {i: TabletopEnv(trials[i].task, image_size=image_size, max_steps=horizons[trials[i].task])
                for i in wave}
        obs = {i: envs[i].reset(seed=trials[i].seed)[0] for i in wave}
        plans: dict[int, list[np.ndarray]] = {i: [] for i in wave}
        active = set(wave)
        for i in wave:
            if i in record:
                trials[i].frames = {c: [obs[i]["pixels"][c]] for c in CAMERAS}
        while active:
            need = sorted(i for i in active if not plans[i])
            if need:
                grids, state = observe(vision, [obs[i] for i in need])
                chunks = policy.sample_actions(grids, [envs[i].task_description() for i in need], state,
                                               steps=flow_steps, generator=gen).numpy()
                for j, i in enumerate(need):
                    plans[i] = list(chunks[j, :execute])
            for i in sorted(active):
                obs[i], _, success, truncated, _ = envs[i].step(plans[i].pop(0))
                trials[i].steps += 1
                if i in record:
                    for c in CAMERAS:
                        trials[i].frames[c].append(obs[i]["pixels"][c])
                if success or truncated:
                    trials[i].success = bool(success)
                    active.discard(i)
                    bar.update(1)
        for env in envs.values():
            env.close()
        if log:
            done = trials[: wave[-1] + 1]
            log(f"evaluate: {wave[-1] + 1}/{len(trials)} trials, success so far "
                f"{np.mean([t.success for t in done]):.3f}")
    bar.close()
    return trials
