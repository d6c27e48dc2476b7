"""FOCA's training signals: future-offset sampling, region targets from V's feature grid, the two losses.

Boxes are [x0, y0, x1, y1] in [0, 1] image coordinates; an all-zero box means "nothing to interact with in
this view" (the objects are out of the wrist camera's field, say) and is masked out of the explicit loss.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def geometric_pmf(gamma: float, k_max: int) -> np.ndarray:
    """P(k) ∝ γ^(k−1)(1−γ) on k = 1..k_max (a Geometric(1−γ) truncated at k_max, renormalised)."""
    k = np.arange(1, k_max + 1)
    p = gamma ** (k - 1) * (1 - gamma)
    return p / p.sum()


def sample_future_offsets(rng: np.random.Generator, n: int, gamma: float, k_max: int) -> np.ndarray:
    """n offsets k ~ truncated Geometric(1−γ) on {1..k_max}."""
    return rng.choice(np.arange(1, k_max + 1), size=n, p=geometric_pmf(gamma, k_max))


def future_indices(t: np.ndarray, k: np.ndarray, last: np.ndarray, frames: int = 1) -> np.ndarray:
    """(n, frames) indices t + j·k for j = 1..frames, clipped to each episode's last frame."""
    j = np.arange(1, frames + 1)
    return np.minimum(t[:, None] + k[:, None] * j[None], last[:, None])


def valid_boxes(boxes: torch.Tensor, min_size: float = 1e-3) -> torch.Tensor:
    """(…, 4) -> bool: the box has positive width and height."""
    return ((boxes[..., 2] - boxes[..., 0]) > min_size) & ((boxes[..., 3] - boxes[..., 1]) > min_size)


def roi_align(grid: torch.Tensor, boxes: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear RoIAlign: grid (B, C, h, w), boxes (B, 4) in [0, 1] -> (B, size·size, C).

    One sample at the centre of each of the size×size bins; an empty box samples the whole image.
    """
    b = grid.shape[0]
    boxes = torch.where(valid_boxes(boxes)[:, None], boxes, boxes.new_tensor([0.0, 0.0, 1.0, 1.0]))
    centres = (torch.arange(size, dtype=grid.dtype, device=grid.device) + 0.5) / size  # bin centres in [0, 1]
    x = boxes[:, 0:1] + (boxes[:, 2:3] - boxes[:, 0:1]) * centres[None]  # (B, size)
    y = boxes[:, 1:2] + (boxes[:, 3:4] - boxes[:, 1:2]) * centres[None]
    gx = x[:, None, :].expand(b, size, size)
    gy = y[:, :, None].expand(b, size, size)
    sample_at = torch.stack([gx, gy], dim=-1) * 2.0 - 1.0  # grid_sample wants [-1, 1], align_corners=False
    out = F.grid_sample(grid, sample_at, mode="bilinear", padding_mode="border", align_corners=False)
    return out.flatten(2).transpose(1, 2)


def region_pool(grid: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Pool(V(I) | B): mean of the patch features whose cells overlap the box (area-weighted), (B, C).

    An empty box pools the whole image, the fallback for views where the region is unknown.
    """
    _, _, h, w = grid.shape
    boxes = torch.where(valid_boxes(boxes)[:, None], boxes, boxes.new_tensor([0.0, 0.0, 1.0, 1.0]))
    cells_x = torch.arange(w, dtype=grid.dtype, device=grid.device)
    cells_y = torch.arange(h, dtype=grid.dtype, device=grid.device)
    ox = (torch.minimum(boxes[:, 2:3] * w, cells_x + 1) - torch.maximum(boxes[:, 0:1] * w, cells_x)).clamp_min(0)
    oy = (torch.minimum(boxes[:, 3:4] * h, cells_y + 1) - torch.maximum(boxes[:, 1:2] * h, cells_y)).clamp_min(0)
    weight = oy[:, :, None] * ox[:, None, :]  # (B, h, w)
    weight = weight / weight.sum(dim=(1, 2), keepdim=True).clamp_min(1e-8)
    return torch.einsum("bchw,bhw->bc", grid, weight)


def explicit_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over (sample, view) pairs with a known future box; pred/target (B, V, N_p, C)."""
    per = ((pred - target) ** 2).mean(dim=(-2, -1))  # (B, V)
    m = mask.float()
    return (per * m).sum() / m.sum().clamp_min(1.0)


def info_nce(z: torch.Tensor, y: torch.Tensor, task_ids: torch.Tensor, temperature: float) -> torch.Tensor:
    """InfoNCE with cosine similarity: row i's positive is y[i]; its negatives are the y[j] of rows whose
    task differs (rows of the same task, other than i itself, are neither positive nor negative).

    z, y: (B, D); task_ids: (B,) int. A row with no negative contributes log(1) = 0 and is left out.
    """
    sim = F.normalize(z, dim=-1) @ F.normalize(y, dim=-1).T / temperature  # (B, B)
    same_task = task_ids[:, None] == task_ids[None, :]
    eye = torch.eye(len(z), dtype=torch.bool, device=z.device)
    allowed = ~same_task | eye
    logits = sim.masked_fill(~allowed, float("-inf"))
    has_negative = (~same_task).any(dim=1)
    if not has_negative.any():
        return z.sum() * 0.0
    loss = -(torch.diagonal(logits) - torch.logsumexp(logits, dim=1))
    return loss[has_negative].mean()
