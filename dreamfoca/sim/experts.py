"""Scripted experts: waypoint programs built from a task's sub-goals, with per-episode variation.

Each episode draws its own speed, hover height, waypoint noise, gripper timing and action noise from the
episode seed, so demonstrations of one task differ the way human teleoperation does. The expert reads
privileged simulator state (object positions); the policy never does.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.scene import CUBE_HALF, PLATE_TOP
from dreamfoca.sim.tasks import REGIONS, SubGoal

GRASP_OFFSET = 0.045  # hand z above a grasped cube's centre
OPEN, CLOSED, PUSH_GRIP = -1.0, 1.0, 0.1


@dataclass
class Waypoint:
    pos: np.ndarray
    grip: float
    tol: float = 0.008
    hold: int = 0  # extra steps to stay once reached (gripper settling)
    timeout: int = 45


@dataclass(frozen=True)
class ExpertStyle:
    """Per-episode variation of the scripted motion."""

    speed: float
    hover: float
    xy_noise: float
    action_noise: float
    close_steps: int

    @staticmethod
    def sample(rng: np.random.Generator) -> ExpertStyle:
        return ExpertStyle(speed=rng.uniform(0.55, 1.0), hover=rng.uniform(0.15, 0.18),
                           xy_noise=rng.uniform(0.0, 0.004), action_noise=rng.uniform(0.0, 0.08),
                           close_steps=int(rng.integers(3, 6)))


class ScriptedExpert:
    """Drives `env` through its task's sub-goals; `act()` returns the next action, `done` when finished."""

    def __init__(self, env: TabletopEnv, seed: int):
        self.env = env
        self.rng = np.random.default_rng([seed, 7919])
        self.style = ExpertStyle.sample(self.rng)
        self._program = self._waypoints()
        self._current: Waypoint | None = next(self._program)
        self._reached_for = 0
        self._elapsed = 0
        self.done = False

    # -------------------------------------------------------------- programs
    def _noisy(self, xy: np.ndarray) -> np.ndarray:
        return xy + self.rng.normal(0.0, self.style.xy_noise, 2)

    def _at(self, xy: np.ndarray, z: float) -> np.ndarray:
        return np.array([xy[0], xy[1], z])

    def _waypoints(self) -> Iterator[Waypoint]:
        for goal in self.env.subgoals:
            yield from self._subgoal(goal)

    def _subgoal(self, goal: SubGoal) -> Iterator[Waypoint]:
        if goal.kind == "reach":
            top = self.env.body_pos(goal.obj)
            xy = self._noisy(top[:2])
            z = top[2] + 0.09
            yield Waypoint(self._at(xy, z), OPEN, tol=0.006, hold=3)
            return
        if goal.kind == "push":
            yield from self._push(goal)
            return
        yield from self._pick(goal.obj)
        if goal.kind == "lift":
            xy = self.env.body_pos(goal.obj)[:2]
            yield Waypoint(self._at(xy, 0.16), CLOSED, hold=3)
            return
        yield from self._place(goal)

    def _pick(self, obj: str) -> Iterator[Waypoint]:
        hover = self.style.hover
        xy = self._noisy(self.env.body_pos(obj)[:2])
        yield Waypoint(self._at(xy, hover), OPEN, tol=0.01)
        xy = self.env.body_pos(obj)[:2] + self.rng.normal(0.0, self.style.xy_noise / 2, 2)
        yield Waypoint(self._at(xy, CUBE_HALF + GRASP_OFFSET + self.rng.uniform(-0.002, 0.004)), OPEN, tol=0.006)
        yield Waypoint(self.env.hand_pos(), CLOSED, tol=1.0, hold=self.style.close_steps)
        yield Waypoint(self._at(self.env.hand_pos()[:2], hover), CLOSED, tol=0.015)

    def _place(self, goal: SubGoal) -> Iterator[Waypoint]:
        hover = self.style.hover
        if goal.kind == "place_at":
            (x0, x1), (y0, y1) = REGIONS[goal.target]
            xy = np.array([self.rng.uniform(x0 + 0.03, x1 - 0.03), self.rng.uniform(y0 + 0.03, y1 - 0.03)])
            release_z = CUBE_HALF + 0.003
        else:
            xy = self._noisy(self.env.body_pos(goal.target)[:2])
            release_z = {"on": PLATE_TOP + CUBE_HALF + 0.006, "in": CUBE_HALF + 0.02,
                         "stack": 3 * CUBE_HALF + 0.004}[goal.kind]
            if goal.kind == "stack":
                xy = self.env.body_pos(goal.target)[:2]
        yield Waypoint(self._at(xy, hover), CLOSED, tol=0.008)
        yield Waypoint(self._at(xy, release_z + GRASP_OFFSET), CLOSED, tol=0.006)
        yield Waypoint(self.env.hand_pos(), OPEN, tol=1.0, hold=3)
        yield Waypoint(self._at(self.env.hand_pos()[:2], hover), OPEN, tol=0.01)

    def _push(self, goal: SubGoal) -> Iterator[Waypoint]:
        hover = self.style.hover
        obj = self.env.body_pos(goal.obj)
        (x0, x1), (y0, y1) = REGIONS[goal.target]
        goal_xy = np.array([np.clip(obj[0], x0 + 0.03, x1 - 0.03), np.clip(obj[1], y0 + 0.03, y1 - 0.03)])
        if goal.target in ("front", "back"):
            goal_xy[0] = (x0 + x1) / 2
        else:
            goal_xy[1] = (y0 + y1) / 2
        direction = goal_xy - obj[:2]
        direction /= np.linalg.norm(direction)
        behind = obj[:2] - direction * (CUBE_HALF + 0.03)
        push_z = CUBE_HALF + 0.05
        yield Waypoint(self._at(behind, hover), PUSH_GRIP, tol=0.01)
        yield Waypoint(self._at(behind, push_z), PUSH_GRIP, tol=0.006)
        end = goal_xy - direction * (CUBE_HALF + 0.012)
        yield Waypoint(self._at(end, push_z), PUSH_GRIP, tol=0.008, timeout=60)
        yield Waypoint(self._at(end - direction * 0.03, push_z + 0.01), PUSH_GRIP, tol=0.01)
        yield Waypoint(self._at(end - direction * 0.03, hover), OPEN, tol=0.015)

    # -------------------------------------------------------------- control
    def act(self) -> np.ndarray:
        """The next action; zeros with the gripper unchanged once the program is finished."""
        while self._current is not None:
            wp = self._current
            err = wp.pos - self.env.hand_pos()
            reached = np.linalg.norm(err) < wp.tol
            if reached:
                self._reached_for += 1
            if (reached and self._reached_for > wp.hold) or self._elapsed >= wp.timeout:
                self._current = next(self._program, None)
                self._reached_for, self._elapsed = 0, 0
                continue
            self._elapsed += 1
            move = err / self.env.max_delta
            norm = np.linalg.norm(move)
            if norm > self.style.speed:
                move *= self.style.speed / norm
            move = move + self.rng.normal(0.0, self.style.action_noise, 3) * (norm > 0.3)
            return np.clip(np.array([*move, wp.grip]), -1.0, 1.0).astype(np.float32)
        self.done = True
        return np.zeros(4, np.float32)


class RandomExplorer(ScriptedExpert):
    """Exploratory play: visits random points (some above objects) with random gripper commands."""

    def _waypoints(self) -> Iterator[Waypoint]:
        names = [o.name for o in self.env.scene_objects]
        for _ in range(int(self.rng.integers(3, 6))):
            if self.rng.random() < 0.5:
                xy = self.env.body_pos(names[int(self.rng.integers(len(names)))])[:2] + self.rng.normal(0, 0.02, 2)
                z = self.rng.uniform(0.1, 0.2)
            else:
                xy = self.rng.uniform([-0.2, -0.22], [0.2, 0.22])
                z = self.rng.uniform(0.1, 0.26)
            grip = float(self.rng.choice([OPEN, CLOSED, PUSH_GRIP]))
            yield Waypoint(self._at(xy, z), grip, tol=0.012, hold=int(self.rng.integers(0, 3)))
