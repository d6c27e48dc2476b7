"""The language-conditioned task suites: target tasks (four LIBERO-like families) and play skills.

A task is data: the scene it runs in, its instruction, the objects the instruction names, and a list of
sub-goals. The success predicate and the scripted expert are both derived from the sub-goals, so they
cannot disagree about what the task means.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

from dreamfoca.sim.scene import SceneObject


@dataclass(frozen=True)
class SubGoal:
    """One step of a task. kinds: on (plate), in (basket), stack (on a cube), push (into a table region),
    lift, reach, place_at (a table region). `target` names an object or a region."""

    kind: str
    obj: str
    target: str = ""


@dataclass(frozen=True)
class Task:
    name: str
    family: str
    instruction: str
    scene: str
    subgoals: tuple[SubGoal, ...]
    named_objects: tuple[str, ...]
    layout: dict[str, str] = field(default_factory=dict)  # object -> region constraint for sampling


def _cube(colour: str, suffix: str = "") -> SceneObject:
    return SceneObject(f"{colour}_cube{suffix}", "cube", colour)


SCENES: dict[str, tuple[SceneObject, ...]] = {
    "object": (_cube("red"), _cube("green"), _cube("blue"), SceneObject("plate", "plate", "white")),
    "spatial": (_cube("yellow", "_a"), _cube("yellow", "_b"), SceneObject("basket", "basket", "brown")),
    "goal": (_cube("red"), _cube("blue"), SceneObject("plate", "plate", "white"),
             SceneObject("basket", "basket", "brown")),
    "long": (_cube("red"), _cube("green"), _cube("blue"), SceneObject("plate", "plate", "white"),
             SceneObject("basket", "basket", "brown")),
    "play": (_cube("red"), _cube("green"), _cube("blue"), _cube("yellow", "_a"),
             SceneObject("plate", "plate", "white"), SceneObject("basket", "basket", "brown")),
}

# Target scenes place every object in its own slot: a nominal (x, y) with +-SLOT_JITTER of uniform jitter
# (and a random yaw for cubes), as LIBERO does with per-object init regions. Layouts vary between episodes,
# but a few dozen demos cover the variation, so the suite measures how well a method uses few demos rather
# than open-ended visual search. The play scene has no slots: pretraining sees layouts anywhere on the table.
SLOT_JITTER = 0.02
SCENE_SLOTS: dict[str, dict[str, tuple[float, float]]] = {
    "object": {"red_cube": (-0.06, -0.14), "green_cube": (-0.06, -0.02), "blue_cube": (-0.06, 0.10),
               "plate": (0.09, 0.0)},
    "spatial": {"yellow_cube_a": (-0.06, -0.12), "yellow_cube_b": (-0.06, 0.12), "basket": (0.08, 0.0)},
    "goal": {"red_cube": (-0.07, -0.14), "blue_cube": (-0.07, 0.0), "plate": (0.08, -0.14),
             "basket": (0.06, 0.15)},
    "long": {"red_cube": (-0.08, -0.14), "green_cube": (-0.08, 0.0), "blue_cube": (-0.08, 0.14),
             "plate": (0.09, -0.1), "basket": (0.08, 0.13)},
}

# Table regions (x range, y range) used by push / place goals and by layout constraints. +x is toward
# the agentview camera ("front"), +y is the right of the agentview image.
REGIONS: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "front": ((0.1, 0.22), (-0.2, 0.2)),
    "back": ((-0.22, -0.1), (-0.2, 0.2)),
    "left": ((-0.15, 0.15), (-0.24, -0.12)),
    "right": ((-0.15, 0.15), (0.12, 0.24)),
    "center_back": ((-0.1, 0.0), (-0.16, 0.16)),
}


def _t(name: str, family: str, instruction: str, subgoals: list[SubGoal], named: list[str],
       layout: dict[str, str] | None = None, scene: str | None = None) -> Task:
    return Task(name, family, instruction, scene or family, tuple(subgoals), tuple(named), layout or {})


TARGET_TASKS: dict[str, Task] = {t.name: t for t in [
    # object: which object
    _t("object_red_plate", "object", "put the red cube on the plate",
       [SubGoal("on", "red_cube", "plate")], ["red_cube", "plate"]),
    _t("object_green_plate", "object", "put the green cube on the plate",
       [SubGoal("on", "green_cube", "plate")], ["green_cube", "plate"]),
    _t("object_blue_plate", "object", "put the blue cube on the plate",
       [SubGoal("on", "blue_cube", "plate")], ["blue_cube", "plate"]),
    # spatial: which of two identical cubes, by location (resolved to an instance at reset)
    _t("spatial_left_basket", "spatial", "put the yellow cube on the left in the basket",
       [SubGoal("in", "@left_yellow", "basket")], ["@left_yellow", "basket"]),
    _t("spatial_right_basket", "spatial", "put the yellow cube on the right in the basket",
       [SubGoal("in", "@right_yellow", "basket")], ["@right_yellow", "basket"]),
    # goal: different goals in one scene
    _t("goal_red_basket", "goal", "put the red cube in the basket",
       [SubGoal("in", "red_cube", "basket")], ["red_cube", "basket"]),
    _t("goal_stack_red_blue", "goal", "stack the red cube on the blue cube",
       [SubGoal("stack", "red_cube", "blue_cube")], ["red_cube", "blue_cube"]),
    _t("goal_push_blue_front", "goal", "push the blue cube to the front of the table",
       [SubGoal("push", "blue_cube", "front")], ["blue_cube"]),  # the goal scene's blue slot is back centre
    # long: two sub-goals in one instruction
    _t("long_red_plate_green_basket", "long", "put the red cube on the plate and the green cube in the basket",
       [SubGoal("on", "red_cube", "plate"), SubGoal("in", "green_cube", "basket")],
       ["red_cube", "green_cube", "plate", "basket"]),
    _t("long_stack_blue_red_then_plate", "long",
       "stack the blue cube on the red cube and put the green cube on the plate",
       [SubGoal("stack", "blue_cube", "red_cube"), SubGoal("on", "green_cube", "plate")],
       ["blue_cube", "red_cube", "green_cube", "plate"]),
]}


EXPLORE_TASK = "play_explore"


def _play_tasks() -> dict[str, Task]:
    """Primitive skills over every object, never a target instruction or goal (pretraining suite)."""
    tasks: list[Task] = []
    cubes = [("red", "red_cube"), ("green", "green_cube"), ("blue", "blue_cube"), ("yellow", "yellow_cube_a")]
    for colour, obj in cubes:
        tasks.append(_t(f"play_reach_{colour}", "play", f"reach the {colour} cube",
                        [SubGoal("reach", obj)], [obj]))
        tasks.append(_t(f"play_lift_{colour}", "play", f"pick up the {colour} cube and lift it",
                        [SubGoal("lift", obj)], [obj]))
        for side in ("left", "right"):
            tasks.append(_t(f"play_push_{colour}_{side}", "play", f"push the {colour} cube to the {side}",
                            [SubGoal("push", obj, side)], [obj]))
        tasks.append(_t(f"play_place_{colour}_back", "play", f"move the {colour} cube to the back of the table",
                        [SubGoal("place_at", obj, "back")], [obj], layout={obj: "front"}))
    tasks.append(_t("play_reach_plate", "play", "reach over the plate", [SubGoal("reach", "plate")], ["plate"]))
    tasks.append(_t("play_reach_basket", "play", "reach over the basket", [SubGoal("reach", "basket")], ["basket"]))
    # exploratory motion: no goal, so it is recorded by the random explorer (see experts.RandomExplorer)
    tasks.append(_t(EXPLORE_TASK, "play", "move the gripper around the table", [], []))
    return {t.name: t for t in tasks}


PLAY_TASKS: dict[str, Task] = _play_tasks()
ALL_TASKS: dict[str, Task] = {**TARGET_TASKS, **PLAY_TASKS}


def get_task(name: str) -> Task:
    if name not in ALL_TASKS:
        raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(ALL_TASKS)}")
    return ALL_TASKS[name]


def resolve_tasks(spec: str | list[str], suite: dict[str, Task]) -> list[Task]:
    """Tasks from a config value: 'all', a family name, or a list of task names."""
    if isinstance(spec, str):
        if spec == "all":
            return list(suite.values())
        family = [t for t in suite.values() if t.family == spec]
        if family:
            return family
        spec = [spec]
    unknown = [n for n in spec if n not in suite]
    if unknown:
        families = sorted({t.family for t in suite.values()})
        close = sorted({m for n in unknown for m in difflib.get_close_matches(str(n), [*families, *suite], 3, 0.6)})
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise ValueError(f"unknown tasks {unknown}; {hint}use 'all', a family {families} or names from: "
                         f"{', '.join(suite)}")
    return [suite[n] for n in spec]
