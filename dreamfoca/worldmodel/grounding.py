"""Instruction grounding maps: where the instruction's objects and targets are, on V's latent grid.

A bag-of-words text embedding entering by FiLM tells a conv net *that* a red cube matters, not *where* it
is, and 5 demos per task do not teach that binding: the fine-tuned model moved whichever cube demos move
most (the critic scored its videos higher on a swapped instruction than on their own). The colour
grounder finds each named object in the real first frame of each view; its box, rasterised onto the
latent grid as cell coverage, enters the video model as input channels: per sub-goal (first
MAX_SUBGOALS), one channel for the object to move and one for its target (a receptacle, the base cube, or
the table region of a push). The maps come from the episode's first frame and stay fixed over a
rollout, so chained chunks need no grounding of generated frames.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import torch

from dreamfoca.data import grounder
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.scene import CAMERAS, CUBE_HALF, SceneObject
from dreamfoca.sim.tasks import REGIONS, SCENES, TARGET_TASKS

MAX_SUBGOALS = 2
CHANNELS = 2 * MAX_SUBGOALS  # (object, target) per sub-goal


def box_coverage(box: np.ndarray, grid: int) -> np.ndarray:
    """(grid, grid) float32: the fraction of each cell covered by a normalised [x0, y0, x1, y1] box."""
    edges = np.arange(grid + 1, dtype=np.float64) / grid
    cover_x = np.clip(np.minimum(edges[1:], box[2]) - np.maximum(edges[:-1], box[0]), 0, None) * grid
    cover_y = np.clip(np.minimum(edges[1:], box[3]) - np.maximum(edges[:-1], box[1]), 0, None) * grid
    return np.outer(cover_y, cover_x).astype(np.float32)


@cache
def region_box(region: str) -> tuple[float, float, float, float]:
    """A table region's box in the agentview image (its corners at cube height, projected)."""
    from dreamfoca.sim.env import TabletopEnv
    from dreamfoca.sim.regions import project_points

    (x0, x1), (y0, y1) = REGIONS[region]
    env = TabletopEnv("goal_push_blue_front")
    env.reset(seed=0)
    corners = np.array([[x, y, CUBE_HALF] for x in (x0, x1) for y in (y0, y1)])
    uv, _ = project_points(env.model, env.data, "agentview", corners, 64, 64)
    env.close()
    lo, hi = np.clip(uv.min(axis=0), 0, 1), np.clip(uv.max(axis=0), 0, 1)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _object_map(frame: np.ndarray, name: str, camera: str, grid: int) -> np.ndarray:
    found = grounder.locate(frame, name, camera)
    return box_coverage(found.box, grid) if found is not None else np.zeros((grid, grid), np.float32)


def goal_maps(first: dict[str, np.ndarray], goals, grid: int) -> torch.Tensor:
    """(2 views, CHANNELS, grid, grid) for sub-goals (`SubGoal`s, the first MAX_SUBGOALS) from each view's first
    frame (RGB uint8): per sub-goal its object's box, and its target's (an object's box, or a table region's in
    the agentview; none for a reach or a lift); zeros where nothing is seen."""
    out = np.zeros((len(CAMERAS), CHANNELS, grid, grid), np.float32)
    for v, cam in enumerate(CAMERAS):
        frame = first[cam]
        for g, goal in enumerate(goals[:MAX_SUBGOALS]):
            out[v, 2 * g] = _object_map(frame, goal.obj, cam, grid)
            if goal.target in REGIONS:
                if cam == "agentview":  # the wrist camera sees no fixed table region
                    out[v, 2 * g + 1] = box_coverage(np.array(region_box(goal.target)), grid)
            elif goal.target:
                out[v, 2 * g + 1] = _object_map(frame, goal.target, cam, grid)
    return torch.from_numpy(out)


def instruction_maps(first: dict[str, np.ndarray], instruction: str, scene: tuple[SceneObject, ...],
                     grid: int) -> torch.Tensor:
    """`goal_maps` of the sub-goals an instruction says (see there).

    Raises `InstructionError` (naming the instruction and the suite's grammar) for text it cannot read.
    """
    return goal_maps(first, parse_instruction(instruction, scene), grid)


def episode_maps(ep, instruction: str, grid: int) -> torch.Tensor:
    """Grounding maps of a recorded target-task episode's first frame for `instruction` (its own or another)."""
    return instruction_maps({c: ep.images[c][0] for c in CAMERAS}, instruction,
                            SCENES[TARGET_TASKS[ep.task_name].scene], grid)
