"""The gripper's track: where the agentview gripper is at each of a chunk's K keyframes, predicted and drawn.

Denoising K keyframes of latents at once, the video model must both decide where the gripper goes and draw it
there, and from a few demos it does the first badly: the generated gripper fades where it started or smears
over the cubes. Where the gripper goes is a few numbers per keyframe, so a small regressor learns it from the
same demos: from the episode's real first frame (its latents, both views), the instruction's grounding maps,
the gripper's current centroid, the time since the first frame and the prompt, it predicts the K agentview
centroids of the next chunk (a soft-argmax over the latent cells plus a bounded offset within a cell). The
video model reads the track rasterised as K maps and only has to draw the gripper there: in training the maps
come from the grounder's centroids of the real future keyframes (teacher forcing), at sampling from the
regressor. A chained chunk's track starts from the last point of the previous one, and the regressor reads
the real first frame, never a generated one, so its input is the same in training and rollout; the time says
how far along the task is (descending to a cube and lifting it pass the same points).

With `hand` the track also carries the hand itself per keyframe: its position (x, y, z) and finger gap, the
recorded `observation.state` scaled by `HAND_SCALE`, after the two centroid coordinates. The 2-D centroid does
not say how high the hand is, and the wrist camera, which moves with the hand, sees exactly that: the regressor
predicts the hand's next K states from its current one (as deltas), and the video model reads them as one more
conditioning vector (FiLM) in both views.

With `motion` both trunks also read the motion the episode's description states (`annotate/motion.py`: peak
speed, travelling height, when the first gripper event happens, the duration). That is the expert's style, which
varies per episode and which no first frame shows: without it the regressor can only average over how fast and
how high the hand might go. With `motion_dropout` a training sample's task timing is unknown (NaN) with that
probability, and the regressor also reads which features are known, so it can be told the style alone
(`annotate.motion.style_only`): a prompt variation's rollout keeps its source demo's style, not that task's timing.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dreamfoca.annotate.motion import MOTION_DIMS, described_motion, style_only
from dreamfoca.data.grounder import gripper_centroids

TRACK_SIGMA = 0.08  # width of a rasterised centroid's Gaussian, in image units (about 2/3 of a latent cell)
TRACK_JITTER = 0.02  # std of the noise on the real centroids the video model is trained on (the regressor errs)
OFFSET_RANGE = 0.0625  # the regressor's offset from its soft-argmax, at most half a cell each way
TIME_FEATURES = 16  # sine and cosine features of the time since the first frame, periods 2 to 2**9 frames
HAND_DIMS = 4  # the hand's x, y, z and finger gap (observation.state)
HAND_SCALE = 5.0  # metres -> track units: the hand's workspace then spans about what the image's 0..1 does


def track_dims(hand: bool) -> int:
    """Numbers per keyframe of a track: the agentview centroid (u, v), then with `hand` the scaled hand state."""
    return 2 + (HAND_DIMS if hand else 0)


def hand_features(state: np.ndarray) -> torch.Tensor:
    """(..., 4) recorded `observation.state` (metres) -> the track's hand part, float32."""
    return torch.from_numpy(np.asarray(state, dtype=np.float32) * HAND_SCALE)


def motion_features(sections: dict[str, str], style: bool = False) -> torch.Tensor:
    """A description's sections -> the (MOTION_DIMS,) float32 motion features a track regressor with `motion`
    reads (`annotate.motion.described_motion`); with `style` the task's timing unknown (NaN, `style_only`), for
    a rollout of another instruction than the described one."""
    features = described_motion(sections)
    return torch.from_numpy(style_only(features) if style else features)


def with_hand(centroids: torch.Tensor, state: np.ndarray | None) -> torch.Tensor:
    """(..., 2) gripper centroids -> track points: as they are without a `state`, else followed by the (..., 4)
    recorded states' hand features."""
    return centroids if state is None else torch.cat([centroids, hand_features(state)], dim=-1)


def track_points(agentview: np.ndarray, state: np.ndarray | None = None) -> torch.Tensor:
    """(B, H, W, 3) uint8 agentview frames and, for a hand track, their (B, 4) recorded states -> (B, 2) or (B, 6)
    track points: of first frames, where a rollout's track starts; of a recorded episode's frames, its real track."""
    return with_hand(first_gripper(agentview), state)


def track_maps(points: torch.Tensor, grid: int) -> torch.Tensor:
    """(B, K, 2) normalised (u, v) centroids, NaN where the gripper is not seen -> (B, K, grid, grid) Gaussian
    maps centred on the cells' centres' coordinates, zeros for a NaN point."""
    centres = (torch.arange(grid, dtype=torch.float32, device=points.device) + 0.5) / grid
    seen = ~torch.isnan(points[..., 0])
    p = torch.nan_to_num(points)
    du = (centres[None, None, None, :] - p[..., 0, None, None]) ** 2
    dv = (centres[None, None, :, None] - p[..., 1, None, None]) ** 2
    return torch.exp(-(du + dv) / (2 * TRACK_SIGMA**2)) * seen[..., None, None]


def first_gripper(agentview: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 agentview frames -> (B, 2) gripper centroids (NaN where the grounder sees none): of
    first frames, the start of a rollout's track; of a recorded episode, its real track."""
    return torch.from_numpy(gripper_centroids(agentview))


def time_features(frames: torch.Tensor) -> torch.Tensor:
    """(B,) frames since the first frame -> (B, TIME_FEATURES) sines and cosines over geometric periods."""
    periods = 2.0 ** torch.linspace(1, 9, TIME_FEATURES // 2, device=frames.device)
    angle = 2 * torch.pi * frames.float()[:, None] / periods
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def _film_trunk(stem: nn.Conv2d, norms: nn.ModuleList, films: nn.ModuleList, convs: nn.ModuleList,
                inp: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """The regressor's FiLM conv trunk: the stem, then residual blocks modulated by `cond`."""
    x = stem(inp)
    for norm, film, conv in zip(norms, films, convs, strict=True):
        scale, shift = film(cond)[:, :, None, None].chunk(2, dim=1)
        x = x + conv(torch.nn.functional.silu(norm(x) * (1 + scale) + shift))
    return x


class HandRegressor(nn.Module):
    """The hand part of a hand track: a trunk of its own (the centroids' trunk keeps its capacity and gradients),
    which also reads the hand's current state, -> the K keyframes' state deltas (B, K * HAND_DIMS)."""

    def __init__(self, inputs: int, hidden: int, blocks: int, cond: int, keyframes: int):
        super().__init__()
        self.stem = nn.Conv2d(inputs, hidden, 3, padding=1)
        self.norms = nn.ModuleList([nn.GroupNorm(8, hidden) for _ in range(blocks)])
        self.films = nn.ModuleList([nn.Linear(cond + HAND_DIMS, 2 * hidden) for _ in range(blocks)])
        self.convs = nn.ModuleList([nn.Conv2d(hidden, hidden, 3, padding=1) for _ in range(blocks)])
        self.head = nn.Linear(hidden, HAND_DIMS * keyframes)

    def forward(self, inp: torch.Tensor, cond: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        x = _film_trunk(self.stem, self.norms, self.films, self.convs, inp, torch.cat([cond, state], dim=-1))
        return self.head(x.mean(dim=(2, 3)))


class GripperTrack(nn.Module):
    """The track regressor: (first frame's latents, grounding maps, current track point, time since the first
    frame, text embedding, with `motion` the described motion) -> (B, K, 2) centroids, or with `hand` (B, K, 6)
    centroids and hand states. With `partial` it also reads which motion features are known (NaN: unknown)."""

    def __init__(self, latent_channels: int, grounding_channels: int, keyframes: int, hidden: int, blocks: int,
                 text_dim: int, grid: int, hand: bool = False, motion: bool = False, partial: bool = False):
        super().__init__()
        self.keyframes, self.grid, self.motion, self.partial = keyframes, grid, motion, partial
        inputs = 2 * latent_channels + 2 * grounding_channels + 1
        cond = text_dim + TIME_FEATURES + (MOTION_DIMS * (1 + partial) if motion else 0)
        self.stem = nn.Conv2d(inputs, hidden, 3, padding=1)
        self.norms = nn.ModuleList([nn.GroupNorm(8, hidden) for _ in range(blocks)])
        self.films = nn.ModuleList([nn.Linear(cond, 2 * hidden) for _ in range(blocks)])
        self.convs = nn.ModuleList([nn.Conv2d(hidden, hidden, 3, padding=1) for _ in range(blocks)])
        self.logits = nn.Conv2d(hidden, keyframes, 1)
        self.offset = nn.Linear(hidden, 2 * keyframes)
        self.hand = HandRegressor(inputs, hidden, blocks, cond, keyframes) if hand else None

    def forward(self, first: torch.Tensor, grounding: torch.Tensor | None, gripper: torch.Tensor,
                elapsed: torch.Tensor, text: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """first (B, 2, C, h, w) the episode's first frame, grounding (B, 2, G, h, w) or None, gripper (B, 2) the
        current centroid with NaN for unseen (B, 6 with the hand state after it), elapsed (B,) frames since the
        first frame, text (B, D), motion (B, MOTION_DIMS) for a regressor that reads it, else None."""
        if self.motion != (motion is not None):
            raise ValueError("this track regressor reads the described motion (annotate.motion); pass it"
                             if self.motion else "this track regressor reads no described motion; pass None")
        if motion is not None:
            known = ~torch.isnan(motion)
            if not self.partial and not known.all():
                raise ValueError("this track regressor was trained on whole described motions and cannot read an "
                                 "unknown (NaN) feature; train it with worldmodel.track_motion_dropout")
            motion = torch.cat([torch.nan_to_num(motion), known.to(motion.dtype)], dim=-1) if self.partial else motion
        b, _, _, h, w = first.shape
        parts = [first.reshape(b, -1, h, w)]
        if grounding is not None:
            parts.append(grounding.reshape(b, -1, h, w))
        parts.append(track_maps(gripper[:, None, :2], self.grid))
        inp = torch.cat(parts, dim=1)
        cond = torch.cat([text, time_features(elapsed), *([] if motion is None else [motion])], dim=-1)
        x = _film_trunk(self.stem, self.norms, self.films, self.convs, inp, cond)
        weights = self.logits(x).reshape(b, self.keyframes, h * w).softmax(dim=-1).reshape(b, self.keyframes, h, w)
        centres = (torch.arange(self.grid, dtype=x.dtype, device=x.device) + 0.5) / self.grid  # the grid is square
        u = (weights.sum(dim=2) * centres).sum(dim=-1)
        v = (weights.sum(dim=3) * centres).sum(dim=-1)
        offset = torch.tanh(self.offset(x.mean(dim=(2, 3)))).reshape(b, self.keyframes, 2) * OFFSET_RANGE
        centroids = torch.stack([u, v], dim=-1) + offset
        if self.hand is None:
            return centroids
        state = gripper[:, 2:]
        hand = state[:, None] + self.hand(inp, cond, state).reshape(b, self.keyframes, HAND_DIMS)  # deltas from now
        return torch.cat([centroids, hand], dim=-1)


def track_loss(pred: torch.Tensor, target: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Mean squared distance of predicted to real centroids (B, K, 2), over the keyframes where the real gripper
    is seen, of the samples `keep` (B,) marks (those whose prompt was not dropped); 0 when there are none. A hand
    track (B, K, 6) adds the squared distance of its hand states over every keyframe of those samples (the state is
    always recorded)."""
    seen = ~torch.isnan(target[..., 0]) & keep[:, None]
    loss = ((pred[..., :2] - torch.nan_to_num(target[..., :2])) ** 2).sum(dim=-1)[seen].mean() if seen.any() \
        else pred.sum() * 0.0
    if target.shape[-1] > 2 and keep.any():
        loss = loss + ((pred[..., 2:] - target[..., 2:]) ** 2).sum(dim=-1)[keep].mean()
    return loss
