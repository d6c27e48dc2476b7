"""The grounded annotator: fills the seven sections from facts, not from a language model.

Facts come from the simulator (the scene's objects, colours and initial positions, re-created from the
episode's task and seed) and from the recorded episode (the gripper path, grasp and release events from
the gripper command and finger gap, duration, speed and jerk). Two episodes of one task therefore read
differently wherever their layouts or motions differ. Offline and deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dreamfoca.sim.env import CONTROL_HZ, TabletopEnv
from dreamfoca.sim.scene import SceneObject
from dreamfoca.sim.tasks import Task

PURPOSE = {
    "object": "recognising a target object by its colour among distractors and moving it to a goal, a basic "
              "pick-and-place capability for sorting and tidying",
    "spatial": "grounding spatial language to tell apart two identical objects by where they stand, needed when "
               "colour alone does not identify the target",
    "goal": "following different goals in one unchanged scene, so the instruction, not the layout, decides the "
            "behaviour",
    "long": "chaining two sub-goals from one instruction in the right order, a step towards long-horizon "
            "household tasks",
    "play": "a primitive manipulation skill that more complex tasks are composed of",
}


def where(xy: np.ndarray) -> str:
    """Coarse table location in the agentview camera's frame (+x toward the camera, +y to its right)."""
    fb = "front" if xy[0] > 0.06 else "back" if xy[0] < -0.06 else "middle"
    lr = "right" if xy[1] > 0.07 else "left" if xy[1] < -0.07 else "centre"
    if fb == "middle" and lr == "centre":
        return "centre of the table"
    if fb == "middle":
        return f"{lr} of the table"
    if lr == "centre":
        return f"{fb} of the table"
    return f"{fb} {lr} of the table"


def describe(obj: SceneObject) -> str:
    return f"{obj.colour} {obj.kind}"


@dataclass
class GripperEvent:
    kind: str  # grasp | release | push
    step: int
    pos: np.ndarray
    gap: float


def gripper_events(state: np.ndarray, action: np.ndarray) -> list[GripperEvent]:
    """Grasp when the command turns to closed, release when it turns to open, push for half-closed motion."""
    cmd = action[:, 3]
    events: list[GripperEvent] = []
    closed = cmd > 0.5
    half = (cmd > -0.5) & (cmd <= 0.5)
    for t in range(len(cmd)):
        settle = min(t + 4, len(cmd) - 1)
        if closed[t] and (t == 0 or not closed[t - 1]):
            events.append(GripperEvent("grasp", t, state[t, :3], float(state[settle, 3])))
        elif t > 0 and not closed[t] and closed[t - 1] and cmd[t] < -0.5:
            events.append(GripperEvent("release", t, state[t, :3], float(state[t, 3])))
        if half[t] and (t == 0 or not half[t - 1]):
            # a push starts where the half-closed hand first comes down low behind the cube
            low = np.flatnonzero(half[t:] & (state[t:, 2] < 0.09))
            at = t + int(low[0]) if low.size else t
            events.append(GripperEvent("push", at, state[at, :3], float(state[at, 3])))
    return events


def motion_stats(state: np.ndarray, fps: int = CONTROL_HZ) -> dict[str, float]:
    pos = state[:, :3].astype(np.float64)
    dt = 1.0 / fps
    vel = np.diff(pos, axis=0) / dt
    jerk = np.diff(pos, n=3, axis=0) / dt**3 if len(pos) > 3 else np.zeros((1, 3))
    return {
        "duration_s": len(pos) * dt,
        "path_cm": float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum() * 100),
        "peak_speed_cms": float(np.linalg.norm(vel, axis=1).max() * 100) if len(vel) else 0.0,
        "mean_speed_cms": float(np.linalg.norm(vel, axis=1).mean() * 100) if len(vel) else 0.0,
        "rms_jerk": float(np.sqrt((np.linalg.norm(jerk, axis=1) ** 2).mean())),
        "max_height_cm": float(pos[:, 2].max() * 100),
        "min_height_cm": float(pos[:, 2].min() * 100),
    }


def _smoothness(rms_jerk: float) -> str:
    if rms_jerk < 40:
        return "smooth and steady"
    if rms_jerk < 90:
        return "mostly smooth with a few brisk accelerations"
    return "quick and somewhat jerky"


class GroundedAnnotator:
    """Seven sections from simulator facts plus the recorded episode (state, action)."""

    name = "grounded"
    model = "grounded-v1"

    def __init__(self):
        self._envs: dict[str, TabletopEnv] = {}

    def _initial_layout(self, task: Task, seed: int) -> tuple[dict[str, np.ndarray], list[str]]:
        if task.name not in self._envs:
            self._envs[task.name] = TabletopEnv(task)
        env = self._envs[task.name]
        env.reset_state(seed)  # positions only: no renderer is created
        return env.positions(), list(env.named_bodies)

    def annotate(self, task: Task, seed: int, state: np.ndarray, action: np.ndarray,
                 fps: int = CONTROL_HZ) -> dict[str, str]:
        positions, named = self._initial_layout(task, seed)
        scene = _Layout({o.name: o for o in self._envs[task.name].scene_objects}, positions, named)
        events = gripper_events(state, action)
        stats = motion_stats(state, fps)
        action_seq, details = _action_sequence(scene, events, stats, state, fps)
        return {
            "Setting": _setting(scene),
            "Robotic Arm": _arm(scene, state),
            "Task": _task_text(scene, task),
            "Action Sequence": action_seq,
            "Environment Interaction": _interaction(scene, task, state, stats),
            "Focus on Details": _focus(details, stats, action, events),
            "Purpose": f"The episode demonstrates {PURPOSE.get(task.family, PURPOSE['play'])}.",
        }


@dataclass
class _Layout:
    """An episode's objects, their initial positions, and the task's named objects as bound for it."""

    objects: dict[str, SceneObject]
    positions: dict[str, np.ndarray]
    named: list[str]

    def nearest(self, p: np.ndarray, kinds: tuple[str, ...]) -> str:
        cands = [n for n, o in self.objects.items() if o.kind in kinds]
        return min(cands, key=lambda n: float(np.hypot(*(self.positions[n][:2] - p[:2]))))

    def at(self, name: str) -> str:
        return where(self.positions[name][:2])


def _setting(scene: _Layout) -> str:
    inventory = ", ".join(f"a {describe(o)} at the {scene.at(n)}" for n, o in scene.objects.items())
    return (f"A tabletop workspace on a brown checkered table under even overhead light holds "
            f"{len(scene.objects)} items: {inventory}. The scene is seen from a fixed front camera and a "
            f"wrist camera.")


def _arm(scene: _Layout, state: np.ndarray) -> str:
    start = state[0, :3]
    first_target = scene.named[0] if scene.named else scene.nearest(start, ("cube", "plate", "basket"))
    d0 = float(np.hypot(*(start[:2] - scene.positions[first_target][:2])) * 100)
    return (f"A grey parallel-jaw gripper with two dark fingers, moved by a Cartesian gantry, starts "
            f"{start[2] * 100:.0f} cm above the {where(start[:2])}, {d0:.0f} cm from the "
            f"{describe(scene.objects[first_target])}. Its fingers open to {state[0, 3] * 100:.0f} cm.")


def _event_lines(scene: _Layout, ev: GripperEvent, fps: int) -> tuple[str, str]:
    """(what the gripper does at the event, the fine detail of how)."""
    t = ev.step / fps
    if ev.kind == "grasp":
        obj = scene.nearest(ev.pos, ("cube",))
        firm = "holds it firmly" if ev.gap > 0.02 else "closes on little or nothing"
        off = float(np.hypot(*(ev.pos[:2] - scene.positions[obj][:2])) * 1000)
        return (f"at {t:.1f} s it closes the fingers on the {describe(scene.objects[obj])} at the "
                f"{scene.at(obj)} and {firm}",
                f"the grasp is centred {off:.0f} mm from the cube's centre at a height of "
                f"{ev.pos[2] * 100:.1f} cm with a {ev.gap * 100:.1f} cm finger gap")
    if ev.kind == "release":
        onto = scene.nearest(ev.pos, ("plate", "basket", "cube"))
        off = float(np.hypot(*(ev.pos[:2] - scene.positions[onto][:2])) * 1000)
        return (f"at {t:.1f} s it opens the fingers above the {describe(scene.objects[onto])}",
                f"the release is {off:.0f} mm from the {describe(scene.objects[onto])}'s centre, "
                f"{ev.pos[2] * 100:.1f} cm above the table")
    obj = scene.nearest(ev.pos, ("cube",))
    return (f"at {t:.1f} s it lowers the half-closed fingers behind the {describe(scene.objects[obj])} "
            f"and pushes it across the table",
            f"the push starts {ev.pos[2] * 100:.1f} cm above the table with the fingers "
            f"{ev.gap * 100:.1f} cm apart, forming a two-pronged pusher")


def _action_sequence(scene: _Layout, events: list[GripperEvent], stats: dict[str, float], state: np.ndarray,
                     fps: int) -> tuple[str, list[str]]:
    """The Action Sequence section and the per-event details that Focus on Details reports."""
    lines = [_event_lines(scene, ev, fps) for ev in events]
    steps = [step for step, _ in lines] or ["it moves without closing the gripper"]
    end = state[-1, :3]
    text = (f"Over {stats['duration_s']:.1f} s the end-effector travels {stats['path_cm']:.0f} cm: "
            + "; ".join(steps) + f"; it finishes {end[2] * 100:.0f} cm above the {where(end[:2])}. "
            f"The motion is {_smoothness(stats['rms_jerk'])} (peak speed {stats['peak_speed_cms']:.0f} "
            f"cm/s, RMS jerk {stats['rms_jerk']:.0f} m/s^3).")
    return text, [detail for _, detail in lines]


def _interaction(scene: _Layout, task: Task, state: np.ndarray, stats: dict[str, float]) -> str:
    low = state[:, 2] < 0.1
    others = [n for n in scene.objects if n not in scene.named]
    if others and low.any():
        clear = min(float(np.hypot(*(state[low, :2] - scene.positions[n][:2]).T).min()) for n in others) * 100
        neighbour = f"it keeps {clear:.0f} cm from the nearest object it does not use when low"
    else:
        neighbour = "no unused object is near its path"
    has_basket = any(o.kind == "basket" for n, o in scene.objects.items() if n in scene.named)
    if any(g.kind == "push" for g in task.subgoals):
        walls = "keeps the fingers low and square behind the cube so it slides without tipping"
    elif has_basket:
        walls = "lifts carried cubes clear of the basket walls before lowering them in"
    else:
        walls = "lifts carried cubes above the other objects before moving sideways"
    return (f"The robot {walls}, travelling at up to {stats['max_height_cm']:.0f} cm and descending to "
            f"{stats['min_height_cm']:.0f} cm only above its targets; {neighbour}.")


def _focus(details: list[str], stats: dict[str, float], action: np.ndarray, events: list[GripperEvent]) -> str:
    corrections = int(np.sum(np.linalg.norm(action[:, :3], axis=1) < 0.15))
    fine = f"{corrections} steps are small corrective motions" if corrections else "there are no corrective steps"
    grip = (" The flat fingertip pads hold the cube by friction alone."
            if any(e.kind == "grasp" for e in events) else "")
    return ("Fine control shows in the approach: " + ("; ".join(details) if details else
            f"the gripper hovers within {stats['min_height_cm']:.0f} cm of its target") + f"; {fine}.{grip}")


def _task_text(scene: _Layout, task: Task) -> str:
    goals = []
    for g in task.subgoals:
        obj, target = _resolve(g.obj, scene.named, task), _resolve(g.target, scene.named, task)
        goals.append(_goal_sentence(g.kind, scene.objects.get(obj), scene.objects.get(target), scene.positions,
                                    obj, target))
    goals = goals[:1] + [f"Then {g[0].lower()}{g[1:]}" for g in goals[1:]]
    return " ".join([f"The operation is to {task.instruction}.", *goals]).strip()


def _resolve(name: str, named: list[str], task: Task) -> str:
    """Map a task's '@left_yellow' alias to the instance the env bound for this episode."""
    if name.startswith("@"):
        return named[list(task.named_objects).index(name)]
    return name


def _goal_sentence(kind: str, obj: SceneObject | None, target: SceneObject | None, positions: dict,
                   obj_name: str, target_name: str) -> str:
    what = f"the {describe(obj)}" if obj else "the gripper"
    origin = f" from the {where(positions[obj_name][:2])}" if obj_name in positions else ""
    if kind in ("on", "in", "stack") and target is not None:
        prep = {"on": "onto", "in": "into", "stack": "on top of"}[kind]
        return (f"It takes {what}{origin} {prep} the {describe(target)} at the "
                f"{where(positions[target_name][:2])}.")
    if kind in ("push", "place_at"):
        verb = "pushes" if kind == "push" else "carries"
        return f"It {verb} {what}{origin} to the {target_name} of the table."
    if kind == "lift":
        return f"It picks up {what}{origin} and lifts it."
    return f"It moves the gripper over {what}{origin}."
