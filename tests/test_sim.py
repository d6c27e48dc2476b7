"""The tabletop suite: gym API, physical grasping, experts, determinism, interaction boxes."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dreamfoca.data.recording import record_episode
from dreamfoca.sim.env import CAMERAS, TabletopEnv, gripper_to_finger_target
from dreamfoca.sim.experts import ScriptedExpert
from dreamfoca.sim.regions import EMPTY_BOX, box_from_mask, box_is_empty, project_points
from dreamfoca.sim.scene import FINGER_MAX_OPEN
from dreamfoca.sim.tasks import PLAY_TASKS, SCENE_SLOTS, SLOT_JITTER, TARGET_TASKS, resolve_tasks


def test_suite_has_ten_tasks_in_four_families():
    families = {t.family for t in TARGET_TASKS.values()}
    assert len(TARGET_TASKS) >= 10
    assert {"object", "spatial", "goal", "long"} <= families
    assert all(len(t.subgoals) == 2 for t in TARGET_TASKS.values() if t.family == "long")


def test_play_suite_never_contains_a_target_instruction_or_goal():
    target_instructions = {t.instruction for t in TARGET_TASKS.values()}
    target_goals = {(g.kind, g.target) for t in TARGET_TASKS.values() for g in t.subgoals}
    for t in PLAY_TASKS.values():
        assert t.instruction not in target_instructions
        assert not {(g.kind, g.target) for g in t.subgoals} & target_goals, t.name


def test_gym_api_and_observation_convention():
    env = TabletopEnv("object_red_plate", image_size=48)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert set(obs["pixels"]) == set(CAMERAS)
    assert obs["pixels"]["agentview"].shape == (48, 48, 3) and obs["pixels"]["agentview"].dtype == np.uint8
    assert obs["agent_pos"].shape == (4,)
    assert info["is_success"] is False
    assert env.task_description() == "put the red cube on the plate"
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(terminated, bool) and isinstance(truncated, bool) and reward in (0.0, 1.0)
    assert env.render().shape == (48, 48, 3)
    # rendering is cheap only without shadows and multisampling
    assert env.model.vis.quality.shadowsize == 0 and env.model.vis.quality.offsamples == 0


def test_actions_are_cartesian_deltas():
    env = TabletopEnv("object_red_plate")
    env.reset(seed=0)
    start = env.hand_pos()
    for _ in range(5):
        env.step(np.array([1.0, 0.0, 0.0, -1.0]))
    moved = env.hand_pos() - start
    assert 0.05 < moved[0] < 5 * env.max_delta + 1e-6
    assert abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01
    assert gripper_to_finger_target(-1.0) == pytest.approx(FINGER_MAX_OPEN)
    assert gripper_to_finger_target(1.0) < 0.0  # closed squeezes past contact


def test_grasp_is_physical_friction_not_a_weld():
    env = TabletopEnv("play_lift_red")
    assert env.model.neq == 0  # no equality constraints that could glue a cube to the hand
    env.reset(seed=1)
    expert = ScriptedExpert(env, seed=1)
    cube_z0 = env.body_pos("red_cube")[2]
    while not expert.done:
        a = expert.act()
        if expert.done:
            break
        env.step(a)
    assert env.is_success() and env.body_pos("red_cube")[2] > cube_z0 + 0.07
    finger_geoms = {env.model.geom("finger_left_geom").id, env.model.geom("finger_right_geom").id}
    cube_geom = env.model.geom("red_cube_geom").id
    touching = {c.geom1 if c.geom2 == cube_geom else c.geom2 for c in env.data.contact[:env.data.ncon]
                if cube_geom in (c.geom1, c.geom2)}
    assert finger_geoms <= touching  # held up by both fingers' contact forces


@pytest.mark.parametrize("task", list(TARGET_TASKS))
def test_expert_solves_every_target_task(task):
    env = TabletopEnv(task)
    results = [record_episode(env, seed).success for seed in range(4)]
    assert all(results), results


def test_same_seed_same_trajectory_and_images():
    a = record_episode(TabletopEnv("spatial_left_basket"), seed=11)
    b = record_episode(TabletopEnv("spatial_left_basket"), seed=11)
    c = record_episode(TabletopEnv("spatial_left_basket"), seed=12)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.state, b.state)
    for cam in CAMERAS:
        np.testing.assert_array_equal(a.images[cam], b.images[cam])
        np.testing.assert_array_equal(a.roi[cam], b.roi[cam])
    assert len(a) != len(c) or not np.array_equal(a.action, c.action)


def test_spatial_alias_binds_the_cube_on_the_left_of_the_image():
    env = TabletopEnv("spatial_left_basket")
    for seed in range(5):
        env.reset(seed=seed)
        left, right = "yellow_cube_a", "yellow_cube_b"
        if env.body_pos(left)[1] > env.body_pos(right)[1]:
            left, right = right, left
        assert env.subgoals[0].obj == left
        (u_left, _), (u_right, _) = project_points(env.model, env.data, "agentview",
                                                   np.stack([env.body_pos(left), env.body_pos(right)]), 64, 64)[0]
        assert u_left < u_right


def test_target_scenes_jitter_objects_inside_their_slots_and_play_spreads_them():
    for name in ("object_red_plate", "goal_push_blue_front", "long_stack_blue_red_then_plate"):
        env = TabletopEnv(name)
        slots = SCENE_SLOTS[env.task.scene]
        spread = []
        for seed in range(8):
            env.reset(seed=seed)
            for obj, (x, y) in slots.items():
                dx, dy = env.body_pos(obj)[:2] - (x, y)
                assert max(abs(dx), abs(dy)) <= SLOT_JITTER + 0.005, (name, seed, obj)  # cubes settle a little
            spread.append(env.body_pos(next(iter(slots)))[:2])
        assert np.ptp(np.array(spread), axis=0).min() > 0.01  # the slot is jittered, not fixed
    env = TabletopEnv("play_reach_red")
    xs = []
    for seed in range(12):
        env.reset(seed=seed)
        xs.append(env.body_pos("red_cube")[:2])
    assert np.ptp(np.array(xs), axis=0).min() > 4 * SLOT_JITTER  # pretraining sees layouts all over the table


def test_box_from_mask_and_empty_encoding():
    mask = np.zeros((8, 10), bool)
    assert box_is_empty(box_from_mask(mask)) and np.array_equal(box_from_mask(mask), EMPTY_BOX)
    mask[2:5, 3:7] = True
    np.testing.assert_allclose(box_from_mask(mask), [0.3, 0.25, 0.7, 0.625])


def _visible(env: TabletopEnv, seg: np.ndarray, body: str) -> bool:
    geoms = [g for g in range(env.model.ngeom) if env.model.body(env.model.geom_bodyid[g]).name == body]
    return bool(np.isin(seg[..., 0], geoms)[seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)].any())


@pytest.mark.parametrize("task", ["object_blue_plate", "long_red_plate_green_basket"])
def test_projected_objects_and_gripper_fall_inside_their_boxes(task):
    """Independent check of the segmentation boxes: camera projection of body centres (pinhole model)."""
    env = TabletopEnv(task, compute_regions=True)
    env.reset(seed=2)
    expert = ScriptedExpert(env, seed=2)
    size = env.image_size
    checked = 0
    for step in range(200):
        a = expert.act()
        if expert.done:
            break
        _, _, _, _, info = env.step(a)
        if step % 3:
            continue
        for cam in CAMERAS:
            box = info["roi"][cam]
            seg = env.segment_camera(cam)
            points = {n: env.body_pos(n) for n in env.named_bodies}
            points["hand"] = env.hand_pos() - np.array([0.0, 0.0, 0.035])  # between the fingers
            for name, p in points.items():
                uv, front = project_points(env.model, env.data, cam, p, size, size)
                u, v = uv[0]
                inside_image = front[0] and 0 <= u < 1 and 0 <= v < 1
                body = "finger_left" if name == "hand" else name
                if not inside_image or not _visible(env, seg, body):
                    continue
                tol = 1.5 / size
                assert box[0] - tol <= u <= box[2] + tol and box[1] - tol <= v <= box[3] + tol, (cam, name, box, u, v)
                checked += 1
    assert checked > 50


def test_resolve_tasks():
    assert len(resolve_tasks("all", TARGET_TASKS)) == len(TARGET_TASKS)
    assert {t.family for t in resolve_tasks("long", TARGET_TASKS)} == {"long"}
    with pytest.raises(ValueError, match="unknown tasks"):
        resolve_tasks(["object_purple_plate"], TARGET_TASKS)
