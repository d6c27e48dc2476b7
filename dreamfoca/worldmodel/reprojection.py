"""The wrist view reprojected: what the wrist camera would see of the table after the hand moves.

The wrist camera is fixed to the hand, which slides without turning, so moving the hand from p to p' moves the
camera by p' − p and keeps its orientation. Every point of the table plane (z = 0) the moved camera sees is then
a point the camera saw before, at a place its geometry gives exactly: a pixel's ray from the moved camera meets
the table at X, and X projects into the earlier view. Sampling the earlier view there is the moved view as far as
the scene is the flat table; the cubes stand a few centimetres above it and the fingers move with the camera, so
those are approximations, and rays that miss the table sample nothing (zeros).

A video model told where the hand goes (a hand track) must otherwise learn from a few demos how a change of
height zooms and shifts the whole wrist view; the reprojection of the chunk's start frame to each planned hand
position gives it that view's layout directly, on its latent grid.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from dreamfoca.sim.scene import WRIST_CAMERA_POS, WRIST_CAMERA_TARGET, WRIST_FOVY


def _wrist_axes() -> torch.Tensor:
    """(3, 3) the wrist camera's x (right), y (up) and z (backward) axes in world coordinates, as columns."""
    forward = torch.tensor(WRIST_CAMERA_TARGET - WRIST_CAMERA_POS, dtype=torch.float64)
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    right = right / right.norm()
    up = torch.linalg.cross(right, forward)
    return torch.stack([right, up, -forward], dim=1)


def reprojection_grid(start: torch.Tensor, target: torch.Tensor, size: int) -> torch.Tensor:
    """Where each cell of the wrist view at hand positions `target` (B, K, 3) samples the view at `start` (B, 3):
    (B, K, size, size, 2) coordinates in `F.grid_sample`'s convention (x right, y down, −1..1 at the outer edges),
    NaN-free; a cell whose ray misses the table, or whose table point the start view does not see, gets a
    coordinate outside −1..1 (sampled as zeros)."""
    axes = _wrist_axes().to(target)
    scale = 1.0 / math.tan(math.radians(WRIST_FOVY) / 2)  # normalised image coordinate per unit of x / depth
    centres = (torch.arange(size, dtype=target.dtype, device=target.device) + 0.5) / size * 2 - 1
    yn, xn = torch.meshgrid(centres, centres, indexing="ij")  # rows downward
    rays = torch.stack([xn / scale, -yn / scale, -torch.ones_like(xn)], dim=-1) @ axes.T  # (size, size, 3) world
    offset = torch.as_tensor(WRIST_CAMERA_POS, dtype=target.dtype, device=target.device)
    eye = (target + offset)[..., None, None, :]                          # (B, K, 1, 1, 3)
    down = rays[..., 2]
    hits = down < -1e-6
    reach = torch.where(hits, -eye[..., 2] / torch.where(hits, down, -torch.ones_like(down)), torch.zeros_like(down))
    point = eye + reach[..., None] * rays                                # table points, (B, K, size, size, 3)
    seen = (point - (start + offset)[:, None, None, None, :]) @ axes       # in the start camera's frame
    depth = -seen[..., 2]
    visible = hits & (depth > 1e-6)
    safe = torch.where(visible, depth, torch.ones_like(depth))
    grid = torch.stack([scale * seen[..., 0] / safe, -scale * seen[..., 1] / safe], dim=-1)
    return torch.where(visible[..., None], grid, torch.full_like(grid, 2.0))


def reproject(view: torch.Tensor, start: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) wrist views (pixels or latents on their grid) at hand positions `start` (B, 3) -> (B, K, C, h, w)
    their reprojections to the hand positions `target` (B, K, 3) (module doc), bilinear, zeros off the table."""
    b, c, h, w = view.shape
    if h != w:
        raise ValueError(f"the wrist view is square in this suite; got {h}x{w}")
    k = target.shape[1]
    grid = reprojection_grid(start.to(view.dtype), target.to(view.dtype), h)
    out = F.grid_sample(view.repeat_interleave(k, dim=0), grid.reshape(b * k, h, w, 2), mode="bilinear",
                        padding_mode="zeros", align_corners=False)
    return out.reshape(b, k, c, h, w)
