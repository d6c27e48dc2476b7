"""Train V as an autoencoder on play frames (both cameras), then measure its latent statistics."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dreamfoca.tracking import Track
from dreamfoca.training import RESUME_EVERY, Optimisation, fit
from dreamfoca.vision.encoder import FrozenVision, VisionConfig, to_tensor


def foreground_weight(images: torch.Tensor, mean_image: torch.Tensor) -> torch.Tensor:
    """Per-pixel loss weight: small objects and the gripper differ from the mean frame, so they count more."""
    diff = (images - mean_image).abs().sum(dim=1, keepdim=True)
    return 1.0 + 8.0 * (diff > 0.25).float()


def train_vision(frames: np.ndarray, cfg: VisionConfig, steps: int, batch: int, lr: float, seed: int,
                 log: Callable[[str], None] | None = None, track: Track | None = None, device: str = "cpu",
                 state_path: Path | None = None, checkpoint_every: int = RESUME_EVERY
                 ) -> tuple[FrozenVision, list[float]]:
    """Train V (encoder + decoder) as an autoencoder on uint8 frames, foreground-weighted; then fix its latent
    statistics and freeze it. With `state_path` it resumes from (and keeps) a resume state there, written every
    `checkpoint_every` steps and every `RESUME_SECONDS`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = FrozenVision(cfg)
    params = list(model.encoder.parameters()) + list(model.decoder.parameters())
    mean_image = to_tensor(frames[rng.choice(len(frames), min(2000, len(frames)), replace=False)]).mean(0)

    def objective(x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        recon = model.decoder(model.encoder(x))
        w = foreground_weight(x, mean_image.to(x.device))
        loss = (w * (F.mse_loss(recon, x, reduction="none") + 0.1 * (recon - x).abs())).mean()
        return loss, {"loss": loss}

    opt = Optimisation(steps=steps, lr=lr, schedule="one_cycle", warmup=0.1, clip=None, fused=False, log_every=200,
                       checkpoint_every=checkpoint_every)
    history = fit(model, objective, lambda r: to_tensor(frames[r.integers(0, len(frames), batch)]), opt, rng,
                  params=params, state_path=state_path, desc="pretrain V", log=log, track=track,
                  hint="lower vision.lr", device=device)
    losses = history["loss"]
    model.eval()
    with torch.no_grad():
        sample = frames[rng.choice(len(frames), min(4000, len(frames)), replace=False)]
        raw = torch.cat([model.encoder(to_tensor(sample[i:i + 512])) for i in range(0, len(sample), 512)])
        model.latent_mean.copy_(raw.mean(dim=(0, 2, 3)))
        model.latent_std.copy_(raw.std(dim=(0, 2, 3)).clamp_min(1e-3))
    for p in model.parameters():
        p.requires_grad_(False)
    return model, losses


@torch.no_grad()
def reconstruction_psnr(model: FrozenVision, frames: np.ndarray) -> float:
    x = to_tensor(frames)
    recon = model.decode(model.encode(x))
    mse = F.mse_loss(recon, x).item()
    return float(10 * np.log10(1.0 / max(mse, 1e-10)))
