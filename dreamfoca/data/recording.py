"""Record one expert episode: per-step camera frames, state, action and interaction boxes.

Frame t holds the observation at t and the action taken from it; the final observation (after the last
action) is not stored, as in LeRobot's recording convention.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dreamfoca.atomic import write_bytes_atomic
from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.sim.experts import RandomExplorer, ScriptedExpert


@dataclass
class Episode:
    task_name: str
    instruction: str
    seed: int
    success: bool
    images: dict[str, np.ndarray]  # cam -> (T, H, W, 3) uint8
    state: np.ndarray  # (T, 4) float32
    action: np.ndarray  # (T, 4) float32
    roi: dict[str, np.ndarray]  # cam -> (T, 4) float32
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        """Frames in the episode (synthetic and imported episodes may have no actions)."""
        return len(next(iter(self.images.values())))

    def save(self, path: Path) -> None:
        """Write atomically (temp file, then rename) so an interrupted run never leaves a half episode."""
        arrays = {f"img_{c}": v for c, v in self.images.items()} | {f"roi_{c}": v for c, v in self.roi.items()}
        buf = io.BytesIO()
        np.savez_compressed(buf, state=self.state, action=self.action, **arrays,
                            header=np.array([self.task_name, self.instruction, str(self.seed), str(int(self.success))]))
        write_bytes_atomic(path, buf.getvalue())

    @staticmethod
    def load(path: Path) -> Episode:
        with np.load(path) as z:
            task_name, instruction, seed, success = (str(s) for s in z["header"])
            return Episode(task_name, instruction, int(seed), bool(int(success)),
                           images={c: z[f"img_{c}"] for c in CAMERAS}, state=z["state"], action=z["action"],
                           roi={c: z[f"roi_{c}"] for c in CAMERAS})


def record_episode(env: TabletopEnv, seed: int) -> Episode:
    """Run the scripted expert (the random explorer for goal-less tasks) from `reset(seed)`; keep every step."""
    explore = not env.task.subgoals
    env.compute_regions = True
    obs, info = env.reset(seed=seed)
    agent = RandomExplorer(env, seed) if explore else ScriptedExpert(env, seed)
    frames: dict[str, list] = {c: [] for c in CAMERAS}
    rois: dict[str, list] = {c: [] for c in CAMERAS}
    states, actions = [], []
    for _ in range(env.max_steps):
        action = agent.act()
        if agent.done:
            break
        for c in CAMERAS:
            frames[c].append(obs["pixels"][c])
            rois[c].append(info["roi"][c])
        states.append(obs["agent_pos"])
        actions.append(action)
        obs, _, _, _, info = env.step(action)
    success = bool(agent.done and (explore or env.is_success()))
    return Episode(
        task_name=env.task.name, instruction=env.task_description(), seed=seed, success=success,
        images={c: np.stack(frames[c]) for c in CAMERAS}, state=np.stack(states).astype(np.float32),
        action=np.stack(actions).astype(np.float32), roi={c: np.stack(rois[c]).astype(np.float32) for c in CAMERAS},
    )
