"""Interaction regions from simulator segmentation, and camera projection used to check them.

A box is float32 [x0, y0, x1, y1] in [0, 1] image coordinates (x right, y down), the tightest box around
every pixel of the gripper and of the objects the instruction names. **Empty** (nothing of interest
visible in that camera) is encoded as [0, 0, 0, 0]: a box with zero area. Use `box_is_empty`.
"""

from __future__ import annotations

import mujoco
import numpy as np

EMPTY_BOX = np.zeros(4, dtype=np.float32)


def box_is_empty(box: np.ndarray) -> bool:
    return bool(box[2] <= box[0] or box[3] <= box[1])


def box_from_mask(mask: np.ndarray) -> np.ndarray:
    """Tightest normalised box around the True pixels of an (H, W) mask; EMPTY_BOX when none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return EMPTY_BOX.copy()
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return np.array([cols[0] / w, rows[0] / h, (cols[-1] + 1) / w, (rows[-1] + 1) / h], dtype=np.float32)


def geom_ids_of_bodies(model: mujoco.MjModel, body_names: list[str]) -> np.ndarray:
    """Every geom that belongs to the named bodies or their descendants."""
    wanted = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in body_names}
    if -1 in wanted:
        raise KeyError(f"unknown body in {body_names}")
    ids = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        while b != 0:
            if b in wanted:
                ids.append(g)
                break
            b = int(model.body_parentid[b])
    return np.array(sorted(ids), dtype=np.int32)


def interaction_box(segmentation: np.ndarray, geom_ids: np.ndarray) -> np.ndarray:
    """Box around the pixels whose geom is in `geom_ids`. `segmentation` is MuJoCo's (H, W, 2) id/type."""
    is_geom = segmentation[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    mask = is_geom & np.isin(segmentation[..., 0], geom_ids)
    return box_from_mask(mask)


def project_points(model: mujoco.MjModel, data: mujoco.MjData, camera: str, points: np.ndarray,
                   width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (x right, y down) of world points, and whether each is in front."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    pos = data.cam_xpos[cam]
    rot = data.cam_xmat[cam].reshape(3, 3)
    local = (np.atleast_2d(points) - pos) @ rot  # camera frame: x right, y up, looking along -z
    depth = -local[:, 2]
    focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (0.5 * width + focal * local[:, 0] / depth) / width
        v = (0.5 * height - focal * local[:, 1] / depth) / height
    return np.stack([u, v], axis=1), depth > 0
