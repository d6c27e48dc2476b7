"""Generated latents to frames: V's decoder, optionally composited onto the real first frame.

V's decoder blurs what it draws, the static table and objects included, while the first frame a rollout starts
from is a sharp real image. With a change threshold, each generated frame keeps the first frame's pixels where
the decoded video has not changed since its own first frame and takes the decoded pixels where it has: per
pixel, the weight of the decoded frame is its change from the decoded first frame (|RGB| summed over channels,
dilated by one pixel so that moving edges count as moved) over the threshold, clipped to [0, 1]. A moving camera
(the wrist view) changes nearly everywhere, so it keeps nearly all decoded pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dreamfoca.vision.encoder import FrozenVision


def composite(decoded: torch.Tensor, first: torch.Tensor, threshold: float) -> torch.Tensor:
    """decoded (T, 3, H, W) in [0, 1] with frame 0 the decoded first frame, first (3, H, W) the real one ->
    (T, 3, H, W), frame 0 exactly `first`."""
    change = (decoded - decoded[:1]).abs().sum(dim=-3, keepdim=True)
    weight = (F.max_pool2d(change, 3, stride=1, padding=1) / threshold).clamp(0.0, 1.0)
    return weight * decoded + (1.0 - weight) * first[None]


@torch.no_grad()
def decode_rollout(vision: FrozenVision, latents: torch.Tensor, first: torch.Tensor | None,
                   threshold: float | None) -> torch.Tensor:
    """One view's rollout latents (1 + K, C, h, w), frame 0 the given first frame's -> images (1 + K, 3, H, W) in
    [0, 1]: decoded, and composited onto `first` (3, H, W) when `threshold` is set (worldmodel.composite)."""
    decoded = vision.decode(latents)
    if threshold is None:
        return decoded
    if first is None:
        raise ValueError("compositing (worldmodel.composite) needs the rollout's real first frame")
    return composite(decoded, first.to(decoded.device), threshold)
