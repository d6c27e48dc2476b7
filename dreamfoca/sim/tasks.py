"""The language-conditioned task suites: target tasks (four LIBERO-like families) and play skills.

A task is data: the scene it runs in, its instruction, the objects the instruction names, and a list of
sub-goals. The success predicate and the scripted expert are both derived from the sub-goals, so they
cannot disagree about what the task means.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

import numpy as np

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


def push_path_is_clear(goal: SubGoal, placed: dict[str, np.ndarray], objects: tuple[SceneObject, ...]) -> bool:
    """No other object in the corridor that a pushed cube (and the hand behind it) sweeps to its region."""
    start = placed[goal.obj]
    axis = 0 if goal.target in ("front", "back") else 1
    (x0, x1), (y0, y1) = REGIONS[goal.target]
    lo, hi = ((x0, x1), (y0, y1))[axis]
    end = hi if start[axis] < lo else lo
    span = sorted((start[axis] - 0.08 * np.sign(end - start[axis]), end))
    for obj in objects:
        if obj.name == goal.obj:
            continue
        q = placed[obj.name]
        if span[0] - obj.footprint < q[axis] < span[1] + obj.footprint and \
                abs(q[1 - axis] - start[1 - axis]) < obj.footprint + 0.025:
            return False
    return True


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


def semantics(subgoals: tuple[SubGoal, ...] | list[SubGoal]) -> frozenset[SubGoal]:
    """What a task asks for, order aside: two sub-goal lists with the same end state are the same task."""
    return frozenset(subgoals)


_VERB = {"on": "put", "in": "put", "stack": "stack", "push": "push"}  # each sub-goal kind's verb in the grammar
_PUSH_DIRECTIONS = ("back", "front")  # along the camera axis: the target scenes' slots leave these lanes open


def _colour(obj: str) -> str:
    return {"@left_yellow": "yellow cube on the left", "@right_yellow": "yellow cube on the right"}.get(
        obj, obj.replace("_cube", " cube"))


def _clause(goal: SubGoal, verb: bool = True) -> str:
    """A sub-goal in the target suite's grammar (`sim.instructions.parse_instruction` reads it back)."""
    put = "put " if verb else ""
    if goal.kind == "on":
        return f"{put}the {_colour(goal.obj)} on the plate"
    if goal.kind == "in":
        return f"{put}the {_colour(goal.obj)} in the basket"
    if goal.kind == "stack":
        return f"stack the {_colour(goal.obj)} on the {_colour(goal.target)}"
    return f"push the {_colour(goal.obj)} to the {goal.target} of the table"


def _short(name: str) -> str:
    return name.lstrip("@").replace("_cube", "").replace("_yellow", "")


# New behaviours that exist only as prompts: in the target scenes and grammar, with success predicates and
# experts like every task, but demonstrated nowhere (no demos, not in the pretraining suite, by words or
# meaning), so a method can learn them only from synthetic videos of them.
NOVEL_TASKS: dict[str, Task] = {t.name: t for t in [
    _t("novel_goal_blue_basket", "novel_goal", "put the blue cube in the basket",
       [SubGoal("in", "blue_cube", "basket")], ["blue_cube", "basket"], scene="goal"),  # another object, same goal
    _t("novel_goal_stack_blue_red", "novel_goal", "stack the blue cube on the red cube",
       [SubGoal("stack", "blue_cube", "red_cube")], ["blue_cube", "red_cube"], scene="goal"),  # the stack reversed
    _t("novel_goal_push_red_back", "novel_goal", "push the red cube to the back of the table",
       [SubGoal("push", "red_cube", "back")], ["red_cube"], scene="goal"),  # another object, another direction
    _t("novel_object_stack_green_red", "novel_object", "stack the green cube on the red cube",
       [SubGoal("stack", "green_cube", "red_cube")], ["green_cube", "red_cube"], scene="object"),
    _t("novel_spatial_stack_left_right", "novel_spatial",
       "stack the yellow cube on the left on the yellow cube on the right",
       [SubGoal("stack", "@left_yellow", "@right_yellow")], ["@left_yellow", "@right_yellow"], scene="spatial"),
]}


def _scene_tasks() -> dict[str, Task]:
    """The multitask pretraining suite (LIBERO-90's idea on our scenes): every one- and two-step task that the
    target scenes' objects and the target grammar allow (put on the plate / in the basket, stack, push to the
    front / back, and pairs of those), minus every target and every novel task, by instruction and by sub-goal
    semantics."""
    held_out = [*TARGET_TASKS.values(), *NOVEL_TASKS.values()]
    targets = {semantics(t.subgoals) for t in held_out}
    target_text = {t.instruction for t in held_out}
    tasks: dict[str, Task] = {}
    for scene in ("object", "spatial", "goal", "long"):
        names = {o.name: o for o in SCENES[scene]}
        cubes = [n for n, o in names.items() if o.kind == "cube"]
        if scene == "spatial":
            cubes = ["@left_yellow", "@right_yellow"]
        steps = [SubGoal(k, c, r) for k, r in (("on", "plate"), ("in", "basket")) if r in names for c in cubes]
        steps += [SubGoal("stack", a, b) for a in cubes for b in cubes if a != b]
        nominal = {n: np.array(xy) for n, xy in SCENE_SLOTS[scene].items()}
        slot_of = {"@left_yellow": "yellow_cube_a", "@right_yellow": "yellow_cube_b"}  # where the slots put them
        steps += [SubGoal("push", c, d) for c in cubes for d in _PUSH_DIRECTIONS  # lanes the slots leave open
                  if push_path_is_clear(SubGoal("push", slot_of.get(c, c), d), nominal, SCENES[scene])]
        plans = [[g] for g in steps]
        placing = [g for g in steps if g.kind in ("on", "in", "stack")]
        for a in placing:  # two placements of two different cubes onto different receptacles
            for b in placing:
                moved = {a.obj, b.obj}
                if len(moved) == 2 and a.target != b.target and a.target not in moved and b.target not in moved \
                        and not (a.kind == "stack" and b.kind == "stack"):
                    plans.append([a, b])
        seen: set[frozenset[SubGoal]] = set()
        for plan in plans:
            meaning = semantics(plan)
            instruction = _clause(plan[0])
            if plan[1:]:  # a second clause with the first one's verb leaves it out, as the target suite does
                instruction += f" and {_clause(plan[1], verb=_VERB[plan[1].kind] != _VERB[plan[0].kind])}"
            if meaning in targets or meaning in seen or instruction in target_text:
                continue
            seen.add(meaning)
            slug = "_".join(f"{g.kind}_{_short(g.obj)}_{_short(g.target)}" for g in plan)
            named = list(dict.fromkeys(n for g in plan for n in (g.obj, g.target) if n in names or n[0] == "@"))
            tasks[f"pre_{scene}_{slug}"] = _t(f"pre_{scene}_{slug}", f"pretrain_{scene}", instruction, plan, named,
                                              scene=scene)
    return tasks


# The multitask suite in the target scenes, and the whole pretraining suite (it plus the play primitives)
SCENE_TASKS: dict[str, Task] = _scene_tasks()
PRETRAIN_TASKS: dict[str, Task] = {**PLAY_TASKS, **SCENE_TASKS}
ALL_TASKS: dict[str, Task] = {**TARGET_TASKS, **PRETRAIN_TASKS, **NOVEL_TASKS}


def novel_tasks(spec: str | list[str] | None) -> list[Task]:
    """The `synth.novel_tasks` value: null (none), `all`, a family (`novel_goal`, ...) or names from `NOVEL_TASKS`."""
    return [] if spec is None else resolve_tasks(spec, NOVEL_TASKS)


def novel_variations(tasks: list[Task]) -> list[dict]:
    """Each novel task as a prompt variation of every target task in its scene: rolled out on their real demos'
    first frames (`{source, instruction, novel}`)."""
    return [{"source": t.name, "instruction": n.instruction, "novel": n.name}
            for n in tasks for t in TARGET_TASKS.values() if t.scene == n.scene]


def pretraining_tasks(spec: str | list[str]) -> list[Task]:
    """The `play.tasks` value: `all` (the primitive play skills in the play scene), `multitask` (those plus
    every target-scene task of `SCENE_TASKS`), a family (`play`, `pretrain_object`, ...) or task names."""
    if spec == "all":
        return list(PLAY_TASKS.values())
    if spec == "multitask":
        return list(PRETRAIN_TASKS.values())
    return resolve_tasks(spec, PRETRAIN_TASKS)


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
