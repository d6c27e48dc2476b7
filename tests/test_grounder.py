"""The colour grounder: box IoU, drawn scenes, agreement with the simulator's boxes, projected positions."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from dreamfoca.data.grounder import (
    body_class,
    box_iou,
    box_union,
    detect,
    interaction_box,
    locate,
    side_of,
    track_boxes,
)
from dreamfoca.data.recording import record_episode
from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.sim.regions import EMPTY_BOX, box_is_empty, project_points
from dreamfoca.sim.scene import COLOURS
from dreamfoca.sim.tasks import TARGET_TASKS

TAN = (153, 128, 97)  # the table's base colour
GRIPPER_GREY = (64, 64, 71)  # the fingers' base colour (0.25, 0.25, 0.28)


def rgb(name: str) -> tuple[int, int, int]:
    return tuple(int(round(c * 255)) for c in COLOURS[name])


def blank(size: int = 64) -> np.ndarray:
    img = np.empty((size, size, 3), np.uint8)
    img[:] = TAN
    return img


def px_box(x0: int, y0: int, x1: int, y1: int, size: int = 64) -> np.ndarray:
    """Box of the pixel block cols x0..x1-1, rows y0..y1-1 in the simulator's encoding."""
    return np.array([x0, y0, x1, y1], np.float32) / size


# ----------------------------------------------------------------- box_iou


def test_box_iou_hand_computed():
    a = np.array([0.0, 0.0, 0.5, 0.5])
    assert box_iou(a, a) == pytest.approx(1.0)
    # overlap 0.25 x 0.25 = 0.0625; union 0.25 + 0.25 - 0.0625 = 0.4375
    assert box_iou(a, [0.25, 0.25, 0.75, 0.75]) == pytest.approx(0.0625 / 0.4375)
    # a inside the unit box: 0.25 / 1
    assert box_iou(a, [0.0, 0.0, 1.0, 1.0]) == pytest.approx(0.25)
    # half-overlapping strips: 0.1 * 0.2 = 0.02 over 0.04 + 0.04 - 0.02 = 0.06
    assert box_iou([0.0, 0.0, 0.2, 0.2], [0.1, 0.0, 0.3, 0.2]) == pytest.approx(1 / 3)
    assert box_iou(a, [0.5, 0.0, 1.0, 0.5]) == 0.0  # touching edges
    assert box_iou(a, [0.6, 0.6, 0.9, 0.9]) == 0.0
    assert box_iou(EMPTY_BOX, EMPTY_BOX) == 1.0
    assert box_iou(EMPTY_BOX, a) == 0.0 and box_iou(a, EMPTY_BOX) == 0.0


def test_box_union_ignores_empty_boxes():
    u = box_union([np.array([0.1, 0.2, 0.3, 0.4]), EMPTY_BOX, np.array([0.2, 0.1, 0.5, 0.3])])
    assert np.allclose(u, [0.1, 0.1, 0.5, 0.4]) and u.dtype == np.float32
    assert box_is_empty(box_union([])) and box_is_empty(box_union([EMPTY_BOX]))


def test_body_names_map_to_classes():
    assert body_class("yellow_cube_b") == body_class("@left_yellow") == "yellow_cube"
    assert body_class("red_cube") == "red_cube" and body_class("plate") == "plate"
    assert body_class("finger_left") == body_class("hand") == "gripper"
    with pytest.raises(KeyError):
        body_class("teapot")
    assert side_of(["yellow_cube_a", "basket"], TARGET_TASKS["spatial_right_basket"]) == "right"
    assert side_of(["@left_yellow", "basket"]) == "left"
    assert side_of(["red_cube", "plate"], TARGET_TASKS["object_red_plate"]) is None


# ----------------------------------------------------------------- drawn scenes


def drawn_scene() -> np.ndarray:
    """Tan table; red square at cols 30-39 rows 10-19; white disc r=7 at (16, 44); grey bar; a red speck."""
    img = blank()
    img[10:20, 30:40] = rgb("red")
    yy, xx = np.mgrid[:64, :64]
    img[(xx - 16) ** 2 + (yy - 44) ** 2 <= 49] = rgb("white")
    img[40:48, 40:56] = GRIPPER_GREY
    img[60, 5] = rgb("red")
    return img


def test_drawn_scene_is_detected_in_place():
    dets = detect(drawn_scene())
    (red,) = dets["red_cube"]  # the one-pixel speck is ignored
    assert np.allclose(red.box, px_box(30, 10, 40, 20))
    assert red.centroid == pytest.approx((35 / 64, 15 / 64))
    assert red.pixels == 100 and red.area == pytest.approx(100 / 64**2)
    (plate,) = dets["plate"]
    assert np.allclose(plate.box, px_box(9, 37, 24, 52))
    assert plate.centroid == pytest.approx((16.5 / 64, 44.5 / 64))
    (grip,) = dets["gripper"]
    assert np.allclose(grip.box, px_box(40, 40, 56, 48))
    assert not any(dets[c] for c in ("green_cube", "blue_cube", "yellow_cube", "basket"))


def test_drawn_scene_interaction_box():
    img = drawn_scene()
    box = interaction_box(img, ["red_cube", "plate"])
    assert box.dtype == np.float32 and box.shape == (4,)
    assert np.allclose(box, px_box(9, 10, 56, 52))
    assert np.allclose(interaction_box(img, []), px_box(40, 40, 56, 48))  # the gripper alone
    assert np.allclose(interaction_box(img, ["blue_cube"]), px_box(40, 40, 56, 48))  # not visible
    assert box_is_empty(interaction_box(blank(), ["red_cube", "plate"]))


def test_detection_scales_with_image_size():
    img = drawn_scene().repeat(2, axis=0).repeat(2, axis=1)
    (red,) = detect(img)["red_cube"]
    assert np.allclose(red.box, px_box(30, 10, 40, 20))
    assert red.centroid == pytest.approx((35 / 64, 15 / 64))


def test_left_right_instance_of_two_identical_cubes():
    img = blank()
    img[30:36, 4:10] = rgb("yellow")
    img[30:36, 44:50] = rgb("yellow")
    left, right = px_box(4, 30, 10, 36), px_box(44, 30, 50, 36)
    assert np.allclose(interaction_box(img, ["yellow_cube_a"], which="left"), left)
    assert np.allclose(interaction_box(img, ["@right_yellow"]), right)
    assert np.allclose(interaction_box(img, ["yellow_cube_b"], task=TARGET_TASKS["spatial_left_basket"]), left)
    assert np.allclose(interaction_box(img, ["yellow_cube_a"]), px_box(4, 30, 50, 36))  # no side: both
    assert np.allclose(locate(img, "@right_yellow").box, right)
    # the wrist camera keeps a lone cube only near the image centre line, where the hand works on it
    img[30:36, 44:50] = TAN
    assert box_is_empty(interaction_box(img, ["@left_yellow"], camera="wrist"))
    assert np.allclose(interaction_box(img, ["@left_yellow"], camera="agentview"), left)


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        detect(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError):
        detect(blank(), camera="overhead")


# ----------------------------------------------------------------- real episodes

REAL = [("object_red_plate", 0), ("object_red_plate", 1), ("spatial_right_basket", 0),
        ("spatial_right_basket", 1), ("long_red_plate_green_basket", 0)]


@pytest.fixture(scope="module")
def episodes():
    out = []
    envs: dict[str, TabletopEnv] = {}
    for task, seed in REAL:
        env = envs.setdefault(task, TabletopEnv(task))
        ep = record_episode(env, seed)
        out.append((ep, list(env.named_bodies), env.task))
    return out


def _ious(episodes, cam: str, frames_of=lambda ep, cam: ep.images[cam], per_frame: bool = False) -> np.ndarray:
    v = []
    for ep, named, task in episodes:
        frames = frames_of(ep, cam)
        boxes = ([interaction_box(f, named, cam, task) for f in frames] if per_frame
                 else track_boxes(frames, named, cam, task))
        v.extend(box_iou(b, g) for b, g in zip(boxes, ep.roi[cam], strict=True))
    return np.array(v)


@pytest.mark.parametrize("cam", CAMERAS)
def test_matches_simulator_boxes_on_real_frames(episodes, cam):
    for per_frame in (False, True):
        v = _ious(episodes, cam, per_frame=per_frame)
        assert len(v) > 200
        assert np.mean(v >= 0.5) >= 0.9, (cam, per_frame, np.mean(v >= 0.5))


def _av1_roundtrip(frames: np.ndarray) -> np.ndarray:
    """Frames as a LeRobot dataset stores them (AV1, yuv420p, crf 30), decoded again."""
    av = pytest.importorskip("av")
    buf = io.BytesIO()
    try:
        with av.open(buf, "w", format="mp4") as out:
            stream = out.add_stream("libsvtav1", 10, options={"g": "2", "crf": "30"})
            stream.pix_fmt = "yuv420p"
            stream.height, stream.width = frames.shape[1:3]
            for f in frames:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
            out.mux(stream.encode())
    except Exception as e:  # no AV1 encoder in this PyAV build
        pytest.skip(f"libsvtav1 unavailable: {e}")
    buf.seek(0)
    with av.open(buf) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.mark.parametrize("cam", CAMERAS)
def test_survives_the_dataset_video_codec(episodes, cam, monkeypatch):
    monkeypatch.setenv("SVT_LOG", "1")
    v = _ious(episodes, cam, frames_of=lambda ep, c: _av1_roundtrip(ep.images[c]))
    assert np.mean(v >= 0.5) >= 0.9, np.mean(v >= 0.5)


def test_fast_enough_per_frame(episodes):
    ep, named, task = episodes[-1]
    frames = ep.images["agentview"]
    t = time.perf_counter()
    for f in frames:
        interaction_box(f, named, "agentview", task)
    assert (time.perf_counter() - t) / len(frames) < 0.005


@pytest.mark.parametrize("task", ["object_red_plate", "spatial_left_basket", "long_stack_blue_red_then_plate"])
def test_cube_centroids_match_projected_positions(task):
    env = TabletopEnv(task)
    obs, _ = env.reset(seed=7)
    frame = obs["pixels"]["agentview"]
    dets = detect(frame)
    for obj in env.scene_objects:
        (uv,), (front,) = project_points(env.model, env.data, "agentview", env.body_pos(obj.name), 64, 64)
        assert front
        cls = body_class(obj.name)
        if obj.is_movable:
            nearest = min(dets[cls], key=lambda d: np.hypot(*(np.array(d.centroid) - uv)))
            assert np.hypot(*(np.array(nearest.centroid) - uv)) < 0.04, (obj.name, nearest.centroid, uv)
        else:  # a receptacle's centre lies inside its box
            box = locate(frame, obj.name, detections=dets).box
            assert box[0] <= uv[0] <= box[2] and box[1] <= uv[1] <= box[3], (obj.name, box, uv)
    if env.task.scene == "spatial":  # the instruction's cube is the one the simulator bound
        (uv,), _ = project_points(env.model, env.data, "agentview", env.body_pos(env.named_bodies[0]), 64, 64)
        d = locate(frame, env.task.named_objects[0], detections=dets)
        assert np.hypot(*(np.array(d.centroid) - uv)) < 0.04


def test_goal_check_on_last_frame():
    """What a critic does with `detect`: is the red cube on the plate at the end, and not at the start?"""
    env = TabletopEnv("object_red_plate")
    ep = record_episode(env, seed=3)
    assert ep.success

    def on_plate(frame: np.ndarray) -> bool:
        dets = detect(frame)
        cube, plate = locate(frame, "red_cube", detections=dets), locate(frame, "plate", detections=dets)
        u, v = cube.centroid
        return bool(plate.box[0] <= u <= plate.box[2] and plate.box[1] <= v <= plate.box[3])

    assert not on_plate(ep.images["agentview"][0])
    assert on_plate(env.render_camera("agentview"))
