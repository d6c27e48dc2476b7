"""Colour/contour grounder: interaction boxes and object detections for frames without segmentation.

The simulator labels every recorded frame with an interaction box from its segmentation (see
`dreamfoca.sim.regions`). Frames from a video model or from a user's own camera have no segmentation, so
this module recovers the same box from colour alone. The scene's palette is small and distinct (four
saturated cube colours, a white plate, a brown basket, a dark blue-grey gripper on a tan checker table
over a purple floor), so a colour rule per class plus connected components finds each object in about a
millisecond or less per 64x64 frame.

Two kinds of input matter and the rules are tuned on both: frames straight from the renderer (exact
palette, crisp edges) and frames that went through a LeRobot dataset's video codec (AV1, 4:2:0 chroma),
which is what a video model trained on those datasets reproduces. The codec halves chroma resolution, so
at an edge between two colours a pixel takes a blend of both chromas: tan + purple at the table's edge
looks like the grey gripper, white + tan at the plate's rim looks grey, red + tan looks brown. Three
measures keep such blends out:
  * cube and basket thresholds sit well inside each colour's saturation / value range;
  * the gripper is found from luminance first (dark and nearly neutral in CIELAB), a blend of two
    bright or two chromatic colours rarely is, and a part of it must be 2x2 thick (`CORE`): blends form
    1-pixel lines;
  * plate and basket components must contain a 3x3 core: they are big blobs, halos are thin rings.

Boxes use the simulator's encoding: float32 [x0, y0, x1, y1] in [0, 1] (x right, y down), x1 = (last
col + 1) / W, and [0, 0, 0, 0] for "nothing of interest visible" (`regions.box_is_empty`).

Main entry points:
    detect(image, camera)                       -> {class: [Detection, ...]}, biggest first
    locate(image, name, camera, task)           -> Detection | None, one named object (goal checks)
    interaction_box(image, named, camera, task) -> float32[4], one frame
    track_boxes(frames, named, camera, task)    -> float32[T, 4], one video (keeps '@left_yellow' identity)
    gripper_centroids(frames, camera)           -> float32[T, 2], where the gripper is (NaN: not found)
    box_iou(a, b)                               -> float

Measured by bench/grounder_iou.py: IoU >= 0.5 with the simulator's box on ~100% of rendered frames and
>= 99% of codec frames, both cameras. Outside this palette (other scenes, lighting, real cameras) the
thresholds in CLASS_RANGES / GRIP_MAX_L are what to retune.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dreamfoca.sim.regions import EMPTY_BOX, box_is_empty
from dreamfoca.sim.scene import CAMERAS
from dreamfoca.sim.tasks import Task

# An HSV range is ((h_lo, s_lo, v_lo), (h_hi, s_hi, v_hi)) in OpenCV units: H in [0, 179], S and V in
# [0, 255]; a class is the union of its ranges. Rendered frames measure (5th-95th percentile): table H16
# S89-94 V147-158, floor H138 S95-99 V88-125, basket H13-14 S133-174, plate S0-8 V84-255, gripper H120
# S20-36 V32-186, cubes S>=166 with red H1-2, yellow H25-30, green H62-63, blue H110-114.
HsvRange = tuple[tuple[int, int, int], tuple[int, int, int]]
CLASS_RANGES: dict[str, tuple[HsvRange, ...]] = {
    "red_cube": (((0, 150, 60), (7, 255, 255)), ((170, 150, 60), (179, 255, 255))),
    "yellow_cube": (((20, 150, 100), (36, 255, 255)),),
    "green_cube": (((45, 120, 50), (88, 255, 255)),),
    "blue_cube": (((98, 120, 50), (130, 255, 255)),),
    "basket": (((8, 125, 25), (19, 255, 255)),),
    # bright low-saturation (white; the lit gripper stays below V 190), or the exact rendered white including
    # the plate's shaded side
    "plate": (((0, 0, 190), (179, 45, 255)), ((0, 0, 70), (179, 14, 255))),
    # the rendered gripper exactly: blue-tinted greys (see _gripper_mask for the luminance rule)
    "gripper": (((95, 15, 20), (150, 45, 195)),),
}
CLASSES: tuple[str, ...] = tuple(CLASS_RANGES)

# Components smaller than this many pixels (at 64x64; scaled with image area) are specks and dropped.
MIN_PIXELS: dict[str, int] = {c: 2 for c in CLASSES} | {"plate": 4, "basket": 4, "gripper": 3}
# A component is kept only if it contains at least one CORE x CORE square of the class (1 = no test).
CORE: dict[str, int] = {c: 1 for c in CLASSES} | {"plate": 3, "basket": 3, "gripper": 2}
# Components of one class closer than this many pixels (at 64 px width) are parts of one object split by
# an occluder (a finger across a cube, a cube on the plate); the two yellow cubes stand >= 5 px apart.
MERGE_GAP: dict[str, float] = {c: 2.5 for c in CLASSES} | {"gripper": 4.0, "plate": 3.0, "basket": 3.0}
# A plate partly hidden (a cube on it, the gripper above) can be a ring too thin for a 3x3 core; its pixels
# are pure white though, unlike the grey halos a codec leaves: this many pixels of V >= PLATE_WHITE_V keep it.
PLATE_WHITE_PIXELS = 6
PLATE_WHITE_V = 215

# Gripper by luminance: CIELAB L (0-255 scale) at most this, |a*| and |b*| at most GRIP_CHROMA. The wrist
# camera sees only the gripper's shaded underside (L <= 75) and a plate's grey side reaches L 115-122
# there, so its bound is lower; in the agentview the lit palm and wrist link reach L ~160 (kept by the
# exact-colour range), the dark faces stay below 125 while the table is at L ~140.
GRIP_MAX_L: dict[str, int] = {"agentview": 125, "wrist": 100}
GRIP_CHROMA = (10, 12)
GRIP_REACH = 2  # luminance-rule pixels count only within this many pixels of a 2x2 core


@dataclass(frozen=True)
class Detection:
    """One object instance: normalised box, area as a fraction of the image, normalised (u, v) centroid."""

    cls: str
    box: np.ndarray
    area: float
    centroid: tuple[float, float]
    pixels: int


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boxes; empty vs empty is a perfect match (1.0), empty vs not is 0.0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ea, eb = box_is_empty(a), box_is_empty(b)
    if ea or eb:
        return 1.0 if ea and eb else 0.0
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(iw, 0.0) * max(ih, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def box_union(boxes: list[np.ndarray]) -> np.ndarray:
    """Smallest box containing every non-empty box; EMPTY_BOX when there is none."""
    kept = [b for b in boxes if not box_is_empty(b)]
    if not kept:
        return EMPTY_BOX.copy()
    s = np.stack(kept)
    return np.array([s[:, 0].min(), s[:, 1].min(), s[:, 2].max(), s[:, 3].max()], dtype=np.float32)


def _in_ranges(hsv: np.ndarray, ranges: tuple[HsvRange, ...]) -> np.ndarray:
    mask = cv2.inRange(hsv, np.array(ranges[0][0], np.uint8), np.array(ranges[0][1], np.uint8))
    for lo, hi in ranges[1:]:
        mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    return mask


def _square(k: int) -> np.ndarray:
    return np.ones((k, k), np.uint8)


def _gripper_mask(image: np.ndarray, hsv: np.ndarray, camera: str) -> np.ndarray:
    """Dark near-neutral pixels (luminance rule) near a 2x2 core of them, plus exact gripper colours."""
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB)
    lo = np.array([12, 128 - GRIP_CHROMA[0], 128 - GRIP_CHROMA[1]], np.uint8)
    hi = np.array([GRIP_MAX_L[camera], 128 + GRIP_CHROMA[0], 128 + GRIP_CHROMA[1]], np.uint8)
    dark = cv2.inRange(lab, lo, hi)
    core = cv2.erode(dark, _square(2))
    reach = cv2.dilate(core, _square(2 * GRIP_REACH + 1))
    return (dark & reach) | core | _in_ranges(hsv, CLASS_RANGES["gripper"])


def class_masks(image: np.ndarray, classes: tuple[str, ...] | list[str] = CLASSES,
                camera: str = "agentview") -> dict[str, np.ndarray]:
    """Per class, the uint8 (0/255) mask of pixels whose colour fits the class (before component tests)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; valid: {CAMERAS}")
    image = np.ascontiguousarray(image)
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    return {cls: _gripper_mask(image, hsv, camera) if cls == "gripper" else _in_ranges(hsv, CLASS_RANGES[cls])
            for cls in classes}


def _merge_groups(stats: np.ndarray, gap: float) -> list[list[int]]:
    """Group components whose pixel boxes are within `gap` pixels of each other (transitively)."""
    x0, y0 = stats[:, 0], stats[:, 1]
    x1, y1 = x0 + stats[:, 2], y0 + stats[:, 3]
    dx = np.maximum(x0[:, None] - x1[None, :], x0[None, :] - x1[:, None])
    dy = np.maximum(y0[:, None] - y1[None, :], y0[None, :] - y1[:, None])
    near = np.maximum(dx, dy) <= gap
    group = np.full(len(stats), -1)
    for i in range(len(stats)):
        if group[i] >= 0:
            continue
        members = near[i].copy()
        while True:  # grow to the transitive closure
            grown = near[members].any(axis=0)
            if (grown == members).all():
                break
            members = grown
        group[members] = i
    return [np.flatnonzero(group == g).tolist() for g in np.unique(group)]


def _components(cls: str, mask: np.ndarray, white: np.ndarray | None = None) -> list[Detection]:
    """Connected components of one class's mask: specks and coreless ones dropped, nearby parts merged.

    `white` (plate only): boolean mask of pure-white pixels that exempt a component from the core test."""
    h, w = mask.shape
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return []
    min_px = max(1, int(round(MIN_PIXELS[cls] * (h * w) / (64 * 64))))
    keep = stats[:, cv2.CC_STAT_AREA] >= min_px
    keep[0] = False
    if CORE[cls] > 1 and keep.any():
        cored = np.zeros(n, bool)
        cored[labels[cv2.erode(mask, _square(CORE[cls])) > 0]] = True
        if white is not None:
            cored |= np.bincount(labels[white], minlength=n) >= PLATE_WHITE_PIXELS * (h * w) / (64 * 64)
        keep &= cored
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return []
    stats, cents = stats[idx], cents[idx]
    out = []
    for group in _merge_groups(stats, MERGE_GAP[cls] * w / 64):
        s = stats[group]
        px = s[:, cv2.CC_STAT_AREA].astype(np.float64)
        x0, y0 = s[:, 0].min(), s[:, 1].min()
        x1, y1 = (s[:, 0] + s[:, 2]).max(), (s[:, 1] + s[:, 3]).max()
        cx, cy = (cents[group] * px[:, None]).sum(axis=0) / px.sum()
        out.append(Detection(cls, np.array([x0 / w, y0 / h, x1 / w, y1 / h], np.float32), float(px.sum() / (h * w)),
                             (float((cx + 0.5) / w), float((cy + 0.5) / h)), int(px.sum())))
    return sorted(out, key=lambda d: -d.pixels)


def detect(image: np.ndarray, camera: str = "agentview",
           classes: tuple[str, ...] | list[str] = CLASSES) -> dict[str, list[Detection]]:
    """Per class, its instances in an RGB uint8 frame (any size), biggest first; an absent class maps to [].

    `camera` ('agentview' | 'wrist') selects the gripper's luminance bound; frames from another camera
    are best treated as 'agentview'."""
    masks = class_masks(image, classes, camera)
    white = None
    if "plate" in masks:
        white = (masks["plate"] > 0) & (np.asarray(image).max(axis=2) >= PLATE_WHITE_V)
    return {cls: _components(cls, m, white if cls == "plate" else None) for cls, m in masks.items()}


def gripper_centroids(frames: np.ndarray, camera: str = "agentview") -> np.ndarray:
    """(T, H, W, 3) uint8 frames -> (T, 2) normalised (u, v) centroid of the biggest gripper detection in each,
    NaN where the detector finds none."""
    out = np.full((len(frames), 2), np.nan, np.float32)
    for t, f in enumerate(frames):
        found = detect(f, camera, ("gripper",))["gripper"]
        if found:
            out[t] = found[0].centroid
    return out


def body_class(name: str) -> str:
    """Detector class of a simulator body or instruction alias: 'yellow_cube_b' and '@left_yellow' ->
    'yellow_cube'; 'hand' and the fingers -> 'gripper'."""
    if name.startswith("@") and name.endswith("_yellow"):
        return "yellow_cube"
    if name in ("hand", "finger_left", "finger_right", "gripper"):
        return "gripper"
    for cls in CLASSES:
        if name == cls or name.startswith(cls + "_"):
            return cls
    raise KeyError(f"no detector class for body {name!r}; classes: {', '.join(CLASSES)}")


def side_of(named: list[str], task: Task | None = None) -> str | None:
    """'left' / 'right' when the instruction picks one of two identical cubes by location, else None."""
    for name in [*named, *(task.named_objects if task is not None else ())]:
        if name in ("@left_yellow", "@right_yellow"):
            return name[1:].split("_")[0]
    return None


# Classes with one instance per scene: the biggest detection is the object, smaller ones are codec halos
# or stray pixels (parts split by an occluder were merged already). Plate and basket keep every
# detection: the wrist camera often sees a basket as separate walls.
SINGLE_INSTANCE = ("gripper", "red_cube", "green_cube", "blue_cube")

# The wrist camera sees a lone yellow cube either because the hand is working on it (the target, near the
# image centre line) or because the other one is out of view; a lone blob counts within this band of u.
WRIST_LONE_BAND = 0.3


def pick_side(dets: list[Detection], which: str, camera: str) -> list[Detection]:
    """The instance on the instruction's side among same-coloured detections.

    Both cameras have image +u along world +y (the hand only translates), so 'left' (smaller world y) is
    the smaller centroid u, and of two or more instances the extreme one is taken. The agentview sees the
    whole table, so there a lone instance means the other is hidden behind the gripper; it is kept (the
    hand is usually over the target). For videos `track_boxes` resolves this from earlier frames.
    """
    if which not in ("left", "right"):
        raise ValueError(f"which must be 'left' or 'right', got {which!r}")
    if len(dets) >= 2:
        return [min(dets, key=lambda d: d.centroid[0] if which == "left" else -d.centroid[0])]
    if camera == "wrist" and dets and abs(dets[0].centroid[0] - 0.5) > WRIST_LONE_BAND:
        return []
    return list(dets)


def select(dets: dict[str, list[Detection]], cls: str, camera: str = "agentview",
           side: str | None = None) -> list[Detection]:
    """The detections of `cls` that belong to the named object (see SINGLE_INSTANCE and pick_side)."""
    found = dets.get(cls, [])
    if cls == "yellow_cube" and side is not None:
        return pick_side(found, side, camera)
    return found[:1] if cls in SINGLE_INSTANCE else list(found)


def merged(parts: list[Detection]) -> Detection | None:
    """One detection covering several parts of an object (box union, area-weighted centroid); None if none."""
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    px = np.array([d.pixels for d in parts], np.float64)
    c = (np.array([d.centroid for d in parts]) * px[:, None]).sum(axis=0) / px.sum()
    return Detection(parts[0].cls, box_union([d.box for d in parts]), float(sum(d.area for d in parts)),
                     (float(c[0]), float(c[1])), int(px.sum()))


def locate(image: np.ndarray, name: str, camera: str = "agentview", task: Task | None = None,
           which: str | None = None, detections: dict[str, list[Detection]] | None = None) -> Detection | None:
    """The one detection of a named body or alias ('red_cube', 'plate', '@left_yellow', 'yellow_cube_a' with
    `which`), e.g. for checking a goal on a video's last frame; None when it is not visible."""
    cls = body_class(name)
    dets = detections if detections is not None else detect(image, camera, [cls])
    return merged(select(dets, cls, camera, which or side_of([name], task)))


def interaction_box(image: np.ndarray, named: list[str], camera: str = "agentview", task: Task | None = None,
                    which: str | None = None, detections: dict[str, list[Detection]] | None = None) -> np.ndarray:
    """The simulator's interaction box recovered from colour: union of the gripper and the named objects.

    `named` holds body names (`env.named_bodies`, e.g. ['yellow_cube_b', 'basket']) or the task's own names
    (`task.named_objects`, e.g. ['@left_yellow', 'basket']). When the instruction picks one of two
    identical yellow cubes by location, the side comes from `which` ('left' | 'right'), else from an
    '@left_yellow' style alias in `named` or in `task.named_objects`; without any, every yellow cube
    counts. Pass `detections` (from `detect` on the same frame and camera) to reuse them.
    """
    wanted = ["gripper", *dict.fromkeys(body_class(n) for n in named)]
    dets = detections if detections is not None else detect(image, camera, wanted)
    side = which or side_of(list(named), task)
    return box_union([d.box for cls in wanted for d in select(dets, cls, camera, side)])


# A distractor instance (the yellow cube the instruction does not name) within this distance (normalised
# image units) of where it was last seen is taken to be it; the cubes start >= 0.1 m (~9 px) apart.
DISTRACTOR_RADIUS = 0.06


def _same_class_tracker(side: str):
    """Per-frame chooser among same-coloured instances for a fixed camera, with memory across frames.

    Once both instances are seen, the one on `side` is the target and the others are distractors. Later
    frames first match each distractor to the detection nearest its last position (within
    DISTRACTOR_RADIUS): a distractor is not moved by the task, the target is, and may be carried past the
    distractor so that left/right alone would swap them. The target is the nearest remaining detection.
    """
    state: dict = {"target": None, "distractors": []}

    def choose(found: list[Detection]) -> list[Detection]:
        if state["target"] is None:
            if len(found) < 2:
                return list(found)
            target = pick_side(found, side, "agentview")[0]
            state["target"] = np.array(target.centroid)
            state["distractors"] = [np.array(d.centroid) for d in found if d is not target]
            return [target]
        left = list(found)
        for k, pos in enumerate(state["distractors"]):
            if not left:
                break
            dist = [np.hypot(*(np.array(d.centroid) - pos)) for d in left]
            j = int(np.argmin(dist))
            if dist[j] <= DISTRACTOR_RADIUS:
                state["distractors"][k] = np.array(left.pop(j).centroid)
        if not left:
            return []
        target = min(left, key=lambda d: np.hypot(*(np.array(d.centroid) - state["target"])))
        state["target"] = np.array(target.centroid)
        return [target]

    return choose


def track_boxes(frames: np.ndarray, named: list[str], camera: str = "agentview", task: Task | None = None,
                which: str | None = None) -> np.ndarray:
    """(T, 4) interaction boxes for the frames of one video, in order.

    Equal to `interaction_box` per frame, except that in the agentview (a fixed camera) the instance that
    an '@left_yellow' style instruction names is followed through the video (see _same_class_tracker)
    instead of being re-chosen by left/right on every frame. The wrist camera moves with the hand, so
    positions do not persist there and each frame is chosen on its own.
    """
    wanted = ["gripper", *dict.fromkeys(body_class(n) for n in named)]
    side = which or side_of(list(named), task)
    chooser = _same_class_tracker(side) if side is not None and camera == "agentview" else None
    out = np.zeros((len(frames), 4), np.float32)
    for t, frame in enumerate(frames):
        dets = detect(frame, camera, wanted)
        boxes = []
        for cls in wanted:
            if chooser is not None and cls == "yellow_cube":
                boxes.extend(d.box for d in chooser(dets.get(cls, [])))
            else:
                boxes.extend(d.box for d in select(dets, cls, camera, side))
        out[t] = box_union(boxes)
    return out
