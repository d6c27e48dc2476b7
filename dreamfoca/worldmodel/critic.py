"""The critic that filters generated videos: instruction following x temporal consistency, in [0, 1].

Few-shot video models hallucinate (the paper's appendix shows it), so synthetic rollouts are scored before
anyone trains on them:
- instruction: the colour grounder reads the last keyframes (agentview) and checks each sub-goal parsed from
  the prompt's instruction (cube inside the plate's / basket's box, cube above cube, two same-colour cubes as
  one tower, cube past the front / back band);
- consistency: the share of keyframe steps whose latent change stays within what real demos show (the 99th
  percentile of real step sizes, x1.5), times the share of objects seen in the first frame that are still
  seen later (vanishing objects).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import torch

from dreamfoca.data import grounder
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.regions import project_points
from dreamfoca.sim.scene import CUBE_HALF, SceneObject
from dreamfoca.sim.tasks import REGIONS, SubGoal

PERSISTENT_CLASSES = ("red_cube", "green_cube", "blue_cube", "yellow_cube", "plate", "basket")


@cache
def _band_v(region: str) -> float:
    """Image row (normalised) in the agentview camera of the inner edge of the table's 'front' or 'back' region
    (a cube past it, seen from the camera, is in the region)."""
    from dreamfoca.sim.env import TabletopEnv

    env = TabletopEnv("goal_push_blue_front")
    env.reset(seed=0)
    (x0, x1), _ = REGIONS[region]
    edge = x0 if region == "front" else x1
    uv, _ = project_points(env.model, env.data, "agentview", np.array([[edge, 0.0, CUBE_HALF]]), 64, 64)
    env.close()
    return float(uv[0, 1])


def _tower(frame_dets: dict, cls: str) -> bool:
    """Two cubes of one colour stacked: they merge into one detection about twice as tall as it is wide, or stay
    two detections one above the other."""
    cubes = frame_dets.get(cls, [])
    if len(cubes) == 1:
        b = cubes[0].box
        return bool(b[3] - b[1] >= 1.5 * (b[2] - b[0]))
    if len(cubes) == 2:
        top, base = sorted(cubes, key=lambda d: d.centroid[1])
        width = max(base.box[2] - base.box[0], 1e-3)
        return bool(abs(top.centroid[0] - base.centroid[0]) < 0.7 * width)
    return False


def _inside(point: tuple[float, float], box: np.ndarray, margin: float = 0.02) -> bool:
    return bool(box[0] - margin <= point[0] <= box[2] + margin and box[1] - margin <= point[1] <= box[3] + margin)


def subgoal_visible_done(goal: SubGoal, frame: np.ndarray) -> bool:
    """Whether an agentview frame shows the sub-goal achieved, judged by colour detection alone."""
    dets = grounder.detect(frame, "agentview")
    if goal.kind == "stack" and grounder.body_class(goal.obj) == grounder.body_class(goal.target):
        return _tower(dets, grounder.body_class(goal.obj))  # identical cubes: the tower, not which is on top
    obj = grounder.locate(frame, goal.obj, "agentview", detections=dets)
    if obj is None:
        return False
    if goal.kind in ("on", "in"):
        target = grounder.locate(frame, goal.target, "agentview", detections=dets)
        return target is not None and _inside(obj.centroid, target.box)
    if goal.kind == "stack":
        base = grounder.locate(frame, goal.target, "agentview", detections=dets)
        if base is None:
            return False
        width = max(base.box[2] - base.box[0], 1e-3)
        return bool(abs(obj.centroid[0] - base.centroid[0]) < 0.7 * width and obj.centroid[1] < base.centroid[1])
    if goal.kind == "push" and goal.target == "front":
        return obj.centroid[1] >= _band_v("front")
    if goal.kind == "push" and goal.target == "back":
        return obj.centroid[1] <= _band_v("back")
    return False


@dataclass
class CriticScore:
    instruction: float
    consistency: float
    jump_ok: float
    persistence: float

    @property
    def score(self) -> float:
        return self.instruction * self.consistency

    def as_dict(self) -> dict[str, float]:
        return {"score": round(self.score, 4), "instruction": round(self.instruction, 4),
                "consistency": round(self.consistency, 4), "jump_ok": round(self.jump_ok, 4),
                "persistence": round(self.persistence, 4)}


class Critic:
    def __init__(self, real_step_p99: float, jump_factor: float = 1.5, final_frames: int = 2):
        self.limit = real_step_p99 * jump_factor
        self.final_frames = final_frames

    @staticmethod
    def calibrate(real_latents: list[torch.Tensor], stride: int) -> float:
        """99th percentile of real keyframe-to-keyframe latent step sizes (per view, mean squared change)."""
        steps = [((ep[stride::stride] - ep[:-stride:stride]) ** 2).mean(dim=(-3, -2, -1)).flatten()
                 for ep in real_latents if len(ep) > stride]
        return float(torch.quantile(torch.cat(steps), 0.99)) if steps else 1.0

    def instruction_score(self, frames: np.ndarray, instruction: str, scene: tuple[SceneObject, ...]) -> float:
        goals = parse_instruction(instruction, scene)
        last = frames[-self.final_frames:]
        return float(np.mean([max(subgoal_visible_done(g, f) for f in last) for g in goals]))

    def persistence(self, frames: np.ndarray) -> float:
        first = grounder.detect(frames[0], "agentview", PERSISTENT_CLASSES)
        present = [c for c in PERSISTENT_CLASSES if first.get(c)]
        if not present or len(frames) < 2:
            return 1.0
        later = [grounder.detect(f, "agentview", present) for f in frames[1:]]
        return float(np.mean([[bool(d.get(c)) for c in present] for d in later]))

    def score(self, frames: np.ndarray, latents: torch.Tensor, instruction: str,
              scene: tuple[SceneObject, ...]) -> CriticScore:
        """frames: agentview keyframes (T, H, W, 3) uint8; latents (T, 2, C, h, w) of the same video."""
        steps = ((latents[1:] - latents[:-1]) ** 2).mean(dim=(-3, -2, -1)).flatten()
        jump_ok = float((steps <= self.limit).float().mean()) if len(steps) else 1.0
        persist = self.persistence(frames)
        return CriticScore(self.instruction_score(frames, instruction, scene), jump_ok * persist, jump_ok, persist)
