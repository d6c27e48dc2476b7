"""The frozen vision encoder V (+ decoder): a small conv autoencoder trained on play frames.

V maps a 64x64 image to an 8x8 grid of C-dim patch features (stride 8) and a pooled C-dim vector. It gives
the policy's image tokens, FOCA's future targets, and the latent space the video model works in; the
decoder turns generated latents back into pixels. Latents are standardised with per-channel statistics
measured on the training frames, so every consumer sees unit-scale features.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from dreamfoca.atomic import write_bytes_atomic
from dreamfoca.configuration import FromConfig
from dreamfoca.errors import UserFacingError


@dataclass(frozen=True)
class VisionConfig(FromConfig):
    """image_size: both cameras' frame size (sim.image_size). channels: C, the patch feature dimension. width: the
    hidden conv width (vision.*)."""

    YAML: ClassVar[dict[str, str]] = {"image_size": "sim.image_size", "channels": "vision.channels",
                                      "width": "vision.width"}

    image_size: int
    channels: int
    width: int


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    conv = nn.Conv2d(cin, cout, 4 if stride == 2 else 3, stride=stride, padding=1)
    return nn.Sequential(conv, nn.GroupNorm(8, cout), nn.SiLU())


def _up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(8, cout), nn.SiLU())


class VisionEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        w, c = cfg.width, cfg.channels
        self.net = nn.Sequential(
            _conv(3, w, 2),                                # 64 -> 32
            _conv(w, 2 * w, 2), _conv(2 * w, 2 * w, 1),    # 32 -> 16
            _conv(2 * w, 2 * w, 2),                        # 16 -> 8
            nn.Conv2d(2 * w, c, 3, padding=1),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) in [0, 1] -> raw patch features (B, C, H/8, W/8)."""
        return self.net(images * 2.0 - 1.0)


class VisionDecoder(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        w, c = cfg.width, cfg.channels
        self.net = nn.Sequential(
            _conv(c, 2 * w, 1), _conv(2 * w, 2 * w, 1),
            _up(2 * w, 2 * w),   # 8 -> 16
            _up(2 * w, w),       # 16 -> 32
            _conv(w, w, 1),
            nn.Conv2d(w, 3 * 4, 3, padding=1), nn.PixelShuffle(2),  # 32 -> 64 by sub-pixel conv: no 64x64 stage
        )

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        """raw patch features -> images (B, 3, H, W) in [0, 1]."""
        return torch.sigmoid(self.net(grid))


class FrozenVision(nn.Module):
    """V with its decoder and latent statistics; `encode` gives standardised features, never gradients."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = VisionEncoder(cfg)
        self.decoder = VisionDecoder(cfg)
        self.register_buffer("latent_mean", torch.zeros(cfg.channels))
        self.register_buffer("latent_std", torch.ones(cfg.channels))

    def _norm(self, raw: torch.Tensor) -> torch.Tensor:
        return (raw - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def _denorm(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.latent_std[:, None, None] + self.latent_mean[:, None, None]

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> standardised patch grid (B, C, h, w), computed on V's device and returned on
        the images' device."""
        return self._norm(self.encoder(images.to(self.latent_mean.device))).to(images.device)

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Standardised grid -> images in [0, 1], computed on V's device and returned on z's device."""
        return self.decoder(self._denorm(z.to(self.latent_mean.device))).to(z.device)

    @staticmethod
    def pool(grid: torch.Tensor) -> torch.Tensor:
        """Pooled features (B, C): the mean over the patch grid."""
        return grid.mean(dim=(-2, -1))

    @torch.no_grad()
    def encode_uint8(self, frames: np.ndarray, batch: int = 512) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, C, h, w) standardised features, in batches (the feature cache)."""
        out, device = [], self.latent_mean.device
        for i in range(0, len(frames), batch):  # uint8 to the device (a quarter of the bytes), then scaled there
            x = torch.from_numpy(frames[i:i + batch]).to(device).permute(0, 3, 1, 2).float() / 255.0
            out.append(self.encode(x).cpu())
        return torch.cat(out) if out else torch.zeros(0, self.cfg.channels, 8, 8)


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0


def to_uint8(images: torch.Tensor) -> np.ndarray:
    return (images.clamp(0, 1).permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()


class CheckpointError(UserFacingError, ValueError):
    """A checkpoint that cannot be loaded; the message names the file and the fix."""


def save_checkpoint(path: Path, kind: str, config: dict, state: dict, extra: dict | None = None) -> str:
    """torch.save atomically; returns the content hash recorded beside it."""
    buf = io.BytesIO()
    torch.save({"kind": kind, "config": config, "state": state, "extra": extra or {}}, buf)
    data = buf.getvalue()
    write_bytes_atomic(path, data)
    return hashlib.sha256(data).hexdigest()[:16]


def load_checkpoint(path: Path, kind: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist; run the stage that writes it")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a broken file
        raise CheckpointError(f"checkpoint {path} is corrupt ({type(e).__name__}: {e}); delete it and rerun "
                              f"its stage with force=true") from e
    if not isinstance(blob, dict) or blob.get("kind") != kind:
        found = blob.get("kind") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"checkpoint {path} holds {found!r}, expected {kind!r}")
    return blob


def load_module(path: Path, kind: str, build: Callable[[dict], nn.Module]) -> tuple[nn.Module, dict]:
    """Build a module from a checkpoint's config and load its weights; (module in eval mode, extra)."""
    blob = load_checkpoint(path, kind)
    module = build(blob["config"])
    try:
        module.load_state_dict(blob["state"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not match this version's {kind} architecture "
                              f"({str(e)[:200]}); rerun the stage that wrote it with force=true") from e
    return module.eval(), blob["extra"]


def save_vision(path: Path, model: FrozenVision) -> str:
    return save_checkpoint(path, "vision", asdict(model.cfg), model.state_dict())


def load_vision(path: Path) -> FrozenVision:
    model, _ = load_module(path, "vision", lambda cfg: FrozenVision(VisionConfig(**cfg)))
    for p in model.parameters():
        p.requires_grad_(False)
    return model
