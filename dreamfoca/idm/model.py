"""The inverse dynamics model: V features of frames t and t+H (both views) -> the action chunk a_t..a_{t+H-1},
and a state reader: the V features of one frame -> the proprio state (hand position, finger gap) it shows.

Regression (MSE) by default; `objective=flow` trains a flow-matching head instead (DreamGen's choice) with
the same encoder, so the two can be compared on the same held-out episodes. The state reader is its own small
convolutional network on the frame's grids: it keeps where the hand is on the grid, which the pooled pair
features lose. Synthetic videos carry no state, so the labels take it from here, and with state labels so do
the hand's actions (see `dreamfoca.idm.label`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from dreamfoca.configuration import FromConfig
from dreamfoca.policy.flow import euler_sample, noisy_chunk, training_draws
from dreamfoca.policy.model import Block
from dreamfoca.vision.encoder import load_module
from dreamfoca.worldmodel.model import timestep_embedding


@dataclass(frozen=True, kw_only=True)
class IDMConfig(FromConfig):
    """channels: V's feature dim C (vision.channels). horizon: H, the frame offset in control steps = actions
    predicted (idm.horizon). objective: regression (MSE) or flow (a flow-matching head, DreamGen's choice;
    idm.objective). state_width: the state reader's channels. state_noise: std of the Gaussian noise added to
    the standardised features the state reader trains on (generated frames' features are near real ones, not
    equal). The rest are architecture constants."""

    YAML: ClassVar[dict[str, str]] = {"channels": "vision.channels", "horizon": "idm.horizon",
                                      "objective": "idm.objective"}

    channels: int
    grid: int = 8
    views: int = 2
    action_dim: int = 4
    horizon: int
    hidden: int = 128
    heads: int = 4
    layers: int = 2
    objective: str
    state_width: int = 96
    state_noise: float = 0.05


class StateReader(nn.Module):
    """One frame's V grids, both views stacked as channels, -> its standardised proprio state: three 3×3
    convolutions at the grid's resolution, then a flattening MLP, so the hand's place on the grid counts."""

    def __init__(self, channels: int, views: int, grid: int, width: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(views * channels, width, 3, padding=1), nn.GELU(),
            nn.Conv2d(width, width, 3, padding=1), nn.GELU(),
            nn.Conv2d(width, width, 3, padding=1), nn.GELU(),
            nn.Flatten(), nn.Linear(width * grid * grid, 256), nn.GELU(), nn.Linear(256, 4))

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        """frame: (B, views, C, h, w) -> (B, 4)."""
        return self.net(frame.flatten(1, 2))


class InverseDynamics(nn.Module):
    def __init__(self, cfg: IDMConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden
        self.patch = nn.Conv2d(cfg.channels, d, kernel_size=2, stride=2)
        n_tokens = 2 * cfg.views * (cfg.grid // 2) ** 2
        self.pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, cfg.heads) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        out = cfg.horizon * cfg.action_dim
        self.register_buffer("state_mean", torch.zeros(4))
        self.register_buffer("state_std", torch.ones(4))
        # proprio at t: synthetic videos have none, and the policy needs it
        self.state_reader = StateReader(cfg.channels, cfg.views, cfg.grid, cfg.state_width)
        # the hand's displacement per unit of commanded displacement in the simulator (set from the training data)
        self.register_buffer("follow_gain", torch.ones(()))
        if cfg.objective == "flow":
            self.time = nn.Sequential(nn.Linear(d, d), nn.SiLU())
            self.head = nn.Sequential(nn.Linear(2 * d + out, 2 * d), nn.SiLU(), nn.Linear(2 * d, 2 * d), nn.SiLU(),
                                      nn.Linear(2 * d, out))
        else:
            self.head = nn.Sequential(nn.Linear(d, 2 * d), nn.SiLU(), nn.Linear(2 * d, out))

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """pair: (B, 2 frames, views, C, h, w) standardised V grids -> pooled (B, d)."""
        b = pair.shape[0]
        x = self.patch(pair.flatten(0, 2)).flatten(2).transpose(1, 2).reshape(b, -1, self.cfg.hidden) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x).mean(dim=1)

    def loss(self, pair: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor,
             state: torch.Tensor | None = None) -> torch.Tensor:
        """Masked per-step action loss (+ the state at t, standardised); actions (B, H, A), valid (B, H)."""
        h = self.features(pair)
        state_loss = 0.0
        if state is not None:
            frame = pair[:, 0]
            frame = frame + self.cfg.state_noise * torch.randn_like(frame)
            state_loss = ((self.state_reader(frame) - (state - self.state_mean) / self.state_std) ** 2).mean()
        if self.cfg.objective == "flow":
            rho, noise = training_draws(actions)
            noisy, target = noisy_chunk(actions, rho, noise)
            pred = self._velocity(h, noisy, rho)
        else:
            pred, target = self.head(h).view_as(actions), actions
        err = ((pred - target) ** 2).mean(-1)
        m = valid.float()
        return (err * m).sum() / m.sum().clamp_min(1.0) + state_loss

    @torch.no_grad()
    def predict_state(self, pair: torch.Tensor) -> torch.Tensor:
        """The proprio state at the pair's first frame, (B, 4) in physical units."""
        return self.state_reader(pair[:, 0]) * self.state_std + self.state_mean

    def _velocity(self, h: torch.Tensor, noisy: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        t = self.time(timestep_embedding(rho, self.cfg.hidden))
        return self.head(torch.cat([h, t, noisy.flatten(1)], dim=1)).view_as(noisy)

    @torch.no_grad()
    def predict(self, pair: torch.Tensor, steps: int = 10, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, H, A) action chunks for frame pairs."""
        h = self.features(pair)
        shape = (len(pair), self.cfg.horizon, self.cfg.action_dim)
        if self.cfg.objective == "flow":
            return euler_sample(lambda x, r: self._velocity(h, x, r), shape, steps=steps, generator=generator,
                                device=h.device)
        return self.head(h).view(shape)


def load_idm(path: Path) -> tuple[InverseDynamics, dict]:
    """An IDM checkpoint (eval mode) and its recorded extras."""
    return load_module(path, "idm", lambda cfg: InverseDynamics(IDMConfig(**cfg)))
