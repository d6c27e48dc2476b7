"""`TabletopEnv`: a gymnasium env over the MuJoCo tabletop, in LeRobot's observation convention.

Actions are 4-d in [-1, 1]: a Cartesian hand displacement (scaled by `max_delta` metres per step) and a
gripper command (-1 open ... +1 closed). The hand is moved by stiff position actuators on slide joints
and grasps only through finger friction. State (`agent_pos`) is the hand position and the finger gap.
"""

from __future__ import annotations

import os
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dreamfoca.sim import predicates  # noqa: E402
from dreamfoca.sim.regions import geom_ids_of_bodies, interaction_box  # noqa: E402
from dreamfoca.sim.scene import CAMERAS, CUBE_HALF, FINGER_MAX_OPEN, HAND_START, build_mjcf  # noqa: E402, F401
from dreamfoca.sim.tasks import (  # noqa: E402
    REGIONS,
    SCENE_SLOTS,
    SCENES,
    SLOT_JITTER,
    SubGoal,
    Task,
    get_task,
    push_path_is_clear,
)

CONTROL_HZ = 10
MAX_DELTA = 0.025  # metres of commanded hand displacement per control step at |action| = 1
HAND_LOW = np.array([-0.25, -0.25, 0.062])
HAND_HIGH = np.array([0.25, 0.25, 0.30])
LAYOUT_BOX = ((-0.16, 0.16), (-0.2, 0.2))
GRIPPER_BODIES = ["hand"]


def gripper_to_finger_target(command: float) -> float:
    """-1 -> fully open; +1 -> a target past closed, so a grasped cube is squeezed."""
    return FINGER_MAX_OPEN - (np.clip(command, -1.0, 1.0) + 1.0) / 2.0 * (FINGER_MAX_OPEN + 0.01)


def _aliases(positions: dict[str, np.ndarray]) -> dict[str, str]:
    """'@left_yellow' / '@right_yellow' -> the yellow cube instance on that side of the image (smaller y is
    left), for a scene with two; {} otherwise."""
    if "yellow_cube_a" not in positions or "yellow_cube_b" not in positions:
        return {}
    ya, yb = positions["yellow_cube_a"][1], positions["yellow_cube_b"][1]
    left, right = ("yellow_cube_a", "yellow_cube_b") if ya < yb else ("yellow_cube_b", "yellow_cube_a")
    return {"@left_yellow": left, "@right_yellow": right}


class TabletopEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task: str | Task, image_size: int = 64, max_steps: int = 200,
                 max_delta: float = MAX_DELTA, compute_regions: bool = False, render_mode: str = "rgb_array"):
        self.task = get_task(task) if isinstance(task, str) else task
        self.image_size = int(image_size)
        self.max_steps = int(max_steps)
        self.max_delta = float(max_delta)
        self.compute_regions = compute_regions
        self.render_mode = render_mode
        self.scene_objects = SCENES[self.task.scene]
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(list(self.scene_objects), self.image_size))
        self.data = mujoco.MjData(self.model)
        self.n_substeps = int(round(1.0 / CONTROL_HZ / self.model.opt.timestep))
        self._renderer: mujoco.Renderer | None = None
        self._body_ids = {o.name: self.model.body(o.name).id for o in self.scene_objects}
        self._hand_id = self.model.body("hand").id
        self._qpos_adr = {o.name: self.model.jnt_qposadr[self.model.joint(f"{o.name}_joint").id]
                          for o in self.scene_objects if o.is_movable}
        self._finger_adr = [self.model.jnt_qposadr[self.model.joint(n).id] for n in ("finger_left", "finger_right")]
        self._hand_adr = [self.model.jnt_qposadr[self.model.joint(n).id] for n in ("hand_x", "hand_y", "hand_z")]
        s = self.image_size
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({c: gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for c in CAMERAS}),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.subgoals: tuple[SubGoal, ...] = self.task.subgoals
        self.named_bodies: list[str] = []
        self._roi_geoms = np.zeros(0, np.int32)
        self._steps = 0

    # ----------------------------------------------------------------- layout
    def _sample_layout(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Rejection-sample non-overlapping table positions; `task.layout` constrains some objects."""
        objects = sorted(self.scene_objects, key=lambda o: -o.footprint)  # big receptacles first
        for _ in range(2000):
            placed: dict[str, np.ndarray] = {}
            for obj in objects:
                xy = self._sample_position(obj, placed, rng)
                if xy is None:
                    break
                placed[obj.name] = xy
            if len(placed) == len(objects) and self._layout_is_valid(placed):
                return placed
        raise RuntimeError(f"could not sample a layout for task {self.task.name}")

    def _sample_position(self, obj, placed: dict[str, np.ndarray], rng: np.random.Generator):
        """A task's region constraint first, then the scene's slot (target scenes), else anywhere."""
        region = self.task.layout.get(obj.name)
        slot = SCENE_SLOTS.get(self.task.scene, {}).get(obj.name)
        if region:
            (x0, x1), (y0, y1) = REGIONS[region]
        elif slot:
            (x0, x1), (y0, y1) = ((slot[0] - SLOT_JITTER, slot[0] + SLOT_JITTER),
                                  (slot[1] - SLOT_JITTER, slot[1] + SLOT_JITTER))
        else:
            (x0, x1), (y0, y1) = LAYOUT_BOX
        margin = 0.0 if (region or slot or obj.is_movable) else obj.footprint - 0.03  # receptacles on the table
        footprint = {o.name: o.footprint for o in self.scene_objects}
        for _ in range(50):
            xy = np.array([rng.uniform(x0 + margin, x1 - margin), rng.uniform(y0 + margin, y1 - margin)])
            if all(np.hypot(*(xy - q)) > obj.footprint + footprint[n] + 0.01 for n, q in placed.items()):
                return xy
        return None

    def _layout_is_valid(self, placed: dict[str, np.ndarray]) -> bool:
        if self.task.scene == "spatial":  # the two identical cubes must be clearly left/right
            ya, yb = placed["yellow_cube_a"][1], placed["yellow_cube_b"][1]
            if abs(ya - yb) < 0.1:
                return False
        alias = _aliases(placed)
        return all(push_path_is_clear(replace(g, obj=alias.get(g.obj, g.obj)), placed, self.scene_objects)
                   for g in self.task.subgoals if g.kind == "push")

    def _resolve_aliases(self) -> None:
        """Bind '@left_yellow' style names to the instance at that location for this episode."""
        alias = _aliases({n: self.body_pos(n) for n in self._body_ids})
        self.subgoals = tuple(replace(g, obj=alias.get(g.obj, g.obj), target=alias.get(g.target, g.target))
                              for g in self.task.subgoals)
        self.named_bodies = [alias.get(n, n) for n in self.task.named_objects]
        self._roi_geoms = geom_ids_of_bodies(self.model, GRIPPER_BODIES + self.named_bodies)

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.reset_state(seed)
        return self._observation(), self._info()

    def reset_state(self, seed: int | None) -> None:
        """The initial state for `seed` (layout, hand, settled cubes) without rendering an observation."""
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        layout = self._sample_layout(rng)
        for obj in self.scene_objects:
            x, y = layout[obj.name]
            if obj.is_movable:
                adr = self._qpos_adr[obj.name]
                yaw = rng.uniform(-0.4, 0.4)
                self.data.qpos[adr:adr + 7] = [x, y, CUBE_HALF, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            else:
                self.model.body_pos[self._body_ids[obj.name]] = [x, y, 0.0]
        hand0 = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03)])
        self.data.qpos[self._hand_adr] = hand0
        self.data.qpos[self._finger_adr] = FINGER_MAX_OPEN
        self.data.ctrl[:3] = hand0
        self.data.ctrl[3:5] = FINGER_MAX_OPEN
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=25)  # let the cubes settle onto the table
        self._resolve_aliases()
        self._steps = 0

    def retarget(self, task: Task) -> None:
        """Pursue `task` (same scene) from the current state: an instruction the episode did not start with,
        on the layout its own task sampled. Aliases ('the yellow cube on the left') bind to this layout."""
        if task.scene != self.task.scene:
            raise ValueError(f"task {task.name!r} is in scene {task.scene!r}, the env in {self.task.scene!r}")
        self.task = task
        self._resolve_aliases()

    def step(self, action):
        success, truncated = self.advance(action)
        return self._observation(), float(success), success, truncated, self._info()

    def advance(self, action) -> tuple[bool, bool]:
        """`step` without rendering: (success, truncated). Closed-loop evaluation renders only when the
        policy re-plans (every `execute` steps), which is most of an evaluation's cost otherwise."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        target = np.clip(self.hand_pos() + a[:3] * self.max_delta, HAND_LOW, HAND_HIGH)
        self.data.ctrl[:3] = target - np.asarray(HAND_START)
        self.data.ctrl[3:5] = gripper_to_finger_target(a[3])
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self._steps += 1
        return self.is_success(), self._steps >= self.max_steps

    def observe(self) -> dict:
        """The current observation (renders both cameras)."""
        return self._observation()

    def render(self):
        return self.render_camera("agentview")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def task_description(self) -> str:
        return self.task.instruction

    # ----------------------------------------------------------------- state
    def hand_pos(self) -> np.ndarray:
        return self.data.xpos[self._hand_id].copy()

    def finger_gap(self) -> float:
        return float(self.data.qpos[self._finger_adr].sum())

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self._body_ids[name]].copy()

    def positions(self) -> predicates.Positions:
        pos = {name: self.data.xpos[i].copy() for name, i in self._body_ids.items()}
        pos["hand"] = self.hand_pos()
        return pos

    def subgoal_status(self) -> list[bool]:
        p = self.positions()
        return [predicates.subgoal_done(g, p) for g in self.subgoals]

    def is_success(self) -> bool:
        return all(self.subgoal_status())

    # ----------------------------------------------------------------- rendering
    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        return self._renderer

    def render_camera(self, camera: str) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=camera)
        return self.renderer.render()

    def segment_camera(self, camera: str) -> np.ndarray:
        r = self.renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=camera)
            return r.render()
        finally:
            r.disable_segmentation_rendering()

    def regions(self) -> dict[str, np.ndarray]:
        """Per camera, the interaction box of the gripper and the instruction's objects (see regions.py)."""
        return {c: interaction_box(self.segment_camera(c), self._roi_geoms) for c in CAMERAS}

    def _observation(self) -> dict:
        state = np.array([*self.hand_pos(), self.finger_gap()], dtype=np.float32)
        return {"pixels": {c: self.render_camera(c) for c in CAMERAS}, "agent_pos": state}

    def _info(self) -> dict:
        info = {"is_success": self.is_success(), "task": self.task.instruction}
        if self.compute_regions:
            info["roi"] = self.regions()
        return info
