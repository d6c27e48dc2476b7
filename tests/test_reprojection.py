"""The wrist view reprojected to another hand position, against what MuJoCo renders there."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dreamfoca.sim.env import TabletopEnv
from dreamfoca.worldmodel.reprojection import reproject, reprojection_grid


def cube_centre(frame: np.ndarray, channel: int) -> np.ndarray:
    """(row, col) centroid of the pixels of one saturated primary colour (a cube's faces) in an RGB frame."""
    f = frame.astype(int)
    others = [c for c in range(3) if c != channel]
    mask = (f[..., channel] > 120) & (f[..., others[0]] < 90) & (f[..., others[1]] < 90)
    assert mask.sum() >= 4, "the cube is not in view"
    return np.argwhere(mask).mean(axis=0)


def test_the_reprojected_wrist_view_shows_the_cubes_where_the_moved_camera_sees_them():
    """The hand descends and slides; the first wrist frame reprojected to where the hand went puts the red and
    green cubes within 2.5 px of where the camera renders them there, where the unmoved frame is off by more."""
    env = TabletopEnv("object_red_plate", image_size=64, max_steps=50)
    env.reset_state(5)
    p0, f0 = env.hand_pos(), env.render_camera("wrist")
    for _ in range(6):
        env.advance(np.array([0.2, 0.0, -0.8, -1.0], np.float32))
    p1, f1 = env.hand_pos(), env.render_camera("wrist")
    env.close()
    assert p0[2] - p1[2] > 0.08  # the camera came down a long way: the view zooms in
    view = torch.from_numpy(f0).permute(2, 0, 1)[None].float()
    moved = reproject(view, torch.from_numpy(p0)[None].float(), torch.from_numpy(p1)[None, None].float())
    warped = moved[0, 0].permute(1, 2, 0).clamp(0, 255).numpy().astype(np.uint8)
    for channel in (0, 1):  # the red and the green cube
        seen = cube_centre(f1, channel)
        assert np.linalg.norm(cube_centre(warped, channel) - seen) < 2.5
        assert np.linalg.norm(cube_centre(f0, channel) - seen) > 5.0


def test_a_hand_that_stays_reprojects_its_view_to_itself_and_off_table_rays_sample_nothing():
    p = torch.tensor([[0.01, -0.02, 0.2]])
    view = torch.rand(1, 3, 8, 8)
    same = reproject(view, p, p[:, None])[0, 0]
    torch.testing.assert_close(same, view[0], atol=1e-4, rtol=0)
    grid = reprojection_grid(p, torch.tensor([[[0.01, -0.02, 0.2], [0.3, 0.0, 0.2]]]), 8)
    assert grid.shape == (1, 2, 8, 8, 2) and torch.isfinite(grid).all()
    assert (grid[0, 1].abs() > 1).any()  # moved far sideways: part of the new view was never seen
    with pytest.raises(ValueError, match="square"):
        reproject(torch.rand(1, 3, 8, 6), p, p[:, None])
