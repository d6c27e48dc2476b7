"""Train V as an autoencoder on play frames (both cameras), then measure its latent statistics."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from dreamfoca.tracking import Track
from dreamfoca.vision.encoder import FrozenVision, VisionConfig, to_tensor


def foreground_weight(images: torch.Tensor, mean_image: torch.Tensor) -> torch.Tensor:
    """Per-pixel loss weight: small objects and the gripper differ from the mean frame, so they count more."""
    diff = (images - mean_image).abs().sum(dim=1, keepdim=True)
    return 1.0 + 8.0 * (diff > 0.25).float()


def train_vision(frames: np.ndarray, cfg: VisionConfig, steps: int, batch: int = 64, lr: float = 2e-3,
                 seed: int = 0, log: Callable[[str], None] | None = None, track: Track | None = None
                 ) -> tuple[FrozenVision, list[float]]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = FrozenVision(cfg)
    params = list(model.encoder.parameters()) + list(model.decoder.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1), pct_start=0.1)
    mean_image = to_tensor(frames[rng.choice(len(frames), min(2000, len(frames)), replace=False)]).mean(0)
    losses: list[float] = []
    start = time.time()
    model.train()
    bar = tqdm(range(steps), desc="pretrain V")
    for step in bar:
        x = to_tensor(frames[rng.integers(0, len(frames), batch)])
        recon = model.decoder(model.encoder(x))
        w = foreground_weight(x, mean_image)
        loss = (w * (F.mse_loss(recon, x, reduction="none") + 0.1 * (recon - x).abs())).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if track is not None:
            track(step, {"loss": losses[-1], "lr": sched.get_last_lr()[0]})
        if step % 200 == 0 or step == steps - 1:
            bar.set_postfix_str(f"loss {np.mean(losses[-50:]):.5f}", refresh=False)
        if log and (step % 200 == 0 or step == steps - 1):
            log(f"V step {step} loss {np.mean(losses[-50:]):.5f} ({time.time() - start:.0f}s)")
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
