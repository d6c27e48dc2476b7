"""MJCF for the tabletop: table, a Cartesian parallel-jaw gripper, cubes and receptacles.

The model is generated from a list of scene objects so each task family compiles only what it uses.
Shadows and multisampling are off: with them on a 64x64 frame costs ~100x more to render.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERAS = ("agentview", "wrist")  # every rendered view, in the order datasets, V and the policy stack them
PHYSICS_DT = 0.002  # MuJoCo timestep (s); the env steps physics 1 / (CONTROL_HZ * PHYSICS_DT) times per action
CUBE_HALF = 0.02
PLATE_RADIUS = 0.06
PLATE_TOP = 0.01
BASKET_INNER_HALF = 0.055
BASKET_WALL_HEIGHT = 0.04
FINGER_MAX_OPEN = 0.04  # per finger, metres from the centre line
HAND_START = (0.0, 0.0, 0.22)
TABLE_HALF = (0.32, 0.3)

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.15, 0.12),
    "green": (0.15, 0.7, 0.2),
    "blue": (0.15, 0.3, 0.9),
    "yellow": (0.95, 0.8, 0.1),
    "white": (0.92, 0.92, 0.9),
    "brown": (0.55, 0.35, 0.18),
}


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene. `kind` is cube (free body), plate or basket (static receptacles)."""

    name: str
    kind: str
    colour: str

    @property
    def is_movable(self) -> bool:
        return self.kind == "cube"

    @property
    def footprint(self) -> float:
        """Radius of the disc the object occupies on the table, for layout sampling."""
        return {"cube": 0.045, "plate": PLATE_RADIUS, "basket": BASKET_INNER_HALF + 0.03}[self.kind]


# the wrist camera, fixed to the hand body (which slides without turning): its position and the point it looks at
# in the hand's frame, and its vertical field of view (degrees)
WRIST_CAMERA_POS = np.array([0.07, 0.0, 0.03])
WRIST_CAMERA_TARGET = np.array([0.0, 0.0, -0.09])
WRIST_FOVY = 75.0


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (MuJoCo cameras look along -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *cam_up))


def _cube_xml(obj: SceneObject) -> str:
    r, g, b = COLOURS[obj.colour]
    h = CUBE_HALF
    return f"""
    <body name="{obj.name}" pos="0 0 {h}">
      <freejoint name="{obj.name}_joint"/>
      <geom name="{obj.name}_geom" type="box" size="{h} {h} {h}" rgba="{r} {g} {b} 1" mass="0.05"
            friction="1.5 0.02 0.002" condim="4" class="object"/>
    </body>"""


def _plate_xml(obj: SceneObject) -> str:
    r, g, b = COLOURS[obj.colour]
    return f"""
    <body name="{obj.name}" pos="0 0 0">
      <geom name="{obj.name}_geom" type="cylinder" size="{PLATE_RADIUS} {PLATE_TOP / 2}" pos="0 0 {PLATE_TOP / 2}"
            rgba="{r} {g} {b} 1" class="object"/>
      <geom name="{obj.name}_rim" type="cylinder" size="{PLATE_RADIUS * 0.55} {PLATE_TOP / 2 + 0.0005}"
            pos="0 0 {PLATE_TOP / 2}" rgba="{r * 0.8} {g * 0.8} {b * 0.8} 1" contype="0" conaffinity="0"
            class="object"/>
    </body>"""


def _basket_xml(obj: SceneObject) -> str:
    r, g, b = COLOURS[obj.colour]
    w, t, hh = BASKET_INNER_HALF, 0.005, BASKET_WALL_HEIGHT / 2
    walls = [
        (f"{w + t} 0 {hh}", f"{t} {w + 2 * t} {hh}"),
        (f"{-(w + t)} 0 {hh}", f"{t} {w + 2 * t} {hh}"),
        (f"0 {w + t} {hh}", f"{w} {t} {hh}"),
        (f"0 {-(w + t)} {hh}", f"{w} {t} {hh}"),
    ]
    wall_xml = "\n".join(
        f'      <geom name="{obj.name}_wall{i}" type="box" pos="{p}" size="{s}" rgba="{r} {g} {b} 1" class="object"/>'
        for i, (p, s) in enumerate(walls)
    )
    return f"""
    <body name="{obj.name}" pos="0 0 0">
      <geom name="{obj.name}_geom" type="box" pos="0 0 0.002" size="{w + 2 * t} {w + 2 * t} 0.002"
            rgba="{r * 0.7} {g * 0.7} {b * 0.7} 1" class="object"/>
{wall_xml}
    </body>"""


_BUILDERS = {"cube": _cube_xml, "plate": _plate_xml, "basket": _basket_xml}


def build_mjcf(objects: list[SceneObject], image_size: int = 64) -> str:
    """The scene's MJCF text. Cameras render at `image_size` x `image_size`."""
    unknown = [o.kind for o in objects if o.kind not in _BUILDERS]
    if unknown:
        raise ValueError(f"unknown scene object kinds {unknown}; valid kinds: {sorted(_BUILDERS)}")
    agent_pos = np.array([0.45, 0.0, 0.55])
    agent_axes = look_at_xyaxes(agent_pos, np.array([-0.04, 0.0, 0.0]))
    wx, wy, wz = WRIST_CAMERA_POS
    wrist_axes = look_at_xyaxes(WRIST_CAMERA_POS, WRIST_CAMERA_TARGET)
    bodies = "".join(_BUILDERS[o.kind](o) for o in objects)
    tx, ty = TABLE_HALF
    hx, hy, hz = HAND_START
    return f"""
<mujoco model="dreamfoca_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{max(image_size, 64)}" offheight="{max(image_size, 64)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <default class="object">
      <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="finger">
      <geom friction="2.0 0.05 0.002" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001"
            rgba="0.25 0.25 0.28 1"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64" rgb1="0.62 0.52 0.4"
             rgb2="0.58 0.48 0.37"/>
    <material name="table" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 0 1.2" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.4" rgba="0.36 0.26 0.42 1"/>
    <geom name="table" type="box" size="{tx} {ty} 0.02" pos="0 0 -0.02" material="table"/>
    <camera name="agentview" pos="{agent_pos[0]} {agent_pos[1]} {agent_pos[2]}" xyaxes="{agent_axes}" fovy="50"/>
    <body name="hand" pos="{hx} {hy} {hz}" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="60"/>
      <joint name="hand_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="60"/>
      <joint name="hand_z" type="slide" axis="0 0 1" range="-0.2 0.3" damping="60"/>
      <geom name="palm" type="box" size="0.015 0.05 0.01" mass="0.4" rgba="0.35 0.35 0.4 1"/>
      <geom name="wrist_link" type="cylinder" size="0.012 0.04" pos="0 0 0.05" mass="0.05"
            rgba="0.5 0.5 0.55 1" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="{wx} {wy} {wz}" xyaxes="{wrist_axes}" fovy="{WRIST_FOVY}"/>
      <body name="finger_left" pos="0 0 -0.035" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_MAX_OPEN}" damping="3" armature="0.01"/>
        <geom name="finger_left_geom" type="box" size="0.012 0.005 0.025" pos="0 0.005 0" mass="0.03" class="finger"/>
      </body>
      <body name="finger_right" pos="0 0 -0.035" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_MAX_OPEN}" damping="3" armature="0.01"/>
        <geom name="finger_right_geom" type="box" size="0.012 0.005 0.025" pos="0 -0.005 0" mass="0.03" class="finger"/>
      </body>
    </body>
{bodies}
  </worldbody>
  <actuator>
    <position name="act_x" joint="hand_x" kp="1500" ctrlrange="-0.3 0.3"/>
    <position name="act_y" joint="hand_y" kp="1500" ctrlrange="-0.3 0.3"/>
    <position name="act_z" joint="hand_z" kp="1500" ctrlrange="-0.2 0.3"/>
    <position name="act_finger_left" joint="finger_left" kp="250" ctrlrange="-0.01 {FINGER_MAX_OPEN}"/>
    <position name="act_finger_right" joint="finger_right" kp="250" ctrlrange="-0.01 {FINGER_MAX_OPEN}"/>
  </actuator>
</mujoco>
"""
