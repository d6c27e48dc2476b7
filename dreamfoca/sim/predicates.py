"""Geometric success predicates, one per sub-goal kind, evaluated on body positions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dreamfoca.sim.scene import BASKET_INNER_HALF, BASKET_WALL_HEIGHT, CUBE_HALF, PLATE_RADIUS, PLATE_TOP
from dreamfoca.sim.tasks import REGIONS, SubGoal

Positions = dict[str, np.ndarray]  # body name -> world position, plus "hand"

RESTING_TOL = 0.006  # a cube counts as resting when its centre is this close to its support height


def _on(p: Positions, obj: str, target: str) -> bool:
    d = p[obj][:2] - p[target][:2]
    z = p[obj][2] - p[target][2]
    return bool(np.hypot(*d) < PLATE_RADIUS - 0.012 and PLATE_TOP + CUBE_HALF - RESTING_TOL < z
                < PLATE_TOP + CUBE_HALF + RESTING_TOL)


def _in(p: Positions, obj: str, target: str) -> bool:
    d = np.abs(p[obj][:2] - p[target][:2])
    z = p[obj][2] - p[target][2]
    return bool(d.max() < BASKET_INNER_HALF and z < BASKET_WALL_HEIGHT)


def _stack(p: Positions, obj: str, target: str) -> bool:
    d = p[obj][:2] - p[target][:2]
    dz = p[obj][2] - p[target][2]
    base_on_table = p[target][2] < CUBE_HALF + RESTING_TOL
    return bool(np.hypot(*d) < CUBE_HALF and abs(dz - 2 * CUBE_HALF) < RESTING_TOL and base_on_table)


def in_region(xy: np.ndarray, region: str) -> bool:
    (x0, x1), (y0, y1) = REGIONS[region]
    return bool(x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1)


def _on_table_in_region(p: Positions, obj: str, target: str) -> bool:
    return in_region(p[obj][:2], target) and p[obj][2] < CUBE_HALF + RESTING_TOL


def _lift(p: Positions, obj: str, target: str) -> bool:
    return bool(p[obj][2] > 0.09)


def _reach(p: Positions, obj: str, target: str) -> bool:
    d = p["hand"] - p[obj]
    return bool(np.hypot(d[0], d[1]) < 0.025 and 0.05 < d[2] < 0.14)


PREDICATES: dict[str, Callable[[Positions, str, str], bool]] = {
    "on": _on,
    "in": _in,
    "stack": _stack,
    "push": _on_table_in_region,
    "place_at": _on_table_in_region,
    "lift": _lift,
    "reach": _reach,
}


def subgoal_done(goal: SubGoal, positions: Positions) -> bool:
    return PREDICATES[goal.kind](positions, goal.obj, goal.target)
