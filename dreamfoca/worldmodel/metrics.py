"""Video quality against the real future: PSNR and SSIM per horizon, and PSNR on moving pixels.

Moving-pixel PSNR only counts pixels that change between the first and the compared real frame, so a model
that copies the first frame cannot score well by getting the static background right.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def psnr(pred: torch.Tensor, real: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Images in [0, 1], (..., 3, H, W); `mask` (..., 1, H, W) restricts the error to some pixels."""
    err = (pred - real) ** 2
    if mask is not None:
        m = mask.expand_as(err)
        if m.sum() == 0:
            return float("nan")
        mse = float(err[m].mean())
    else:
        mse = float(err.mean())
    return float(10 * np.log10(1.0 / max(mse, 1e-10)))


def _gaussian_window(size: int = 7, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None].repeat(3, 1, 1, 1)


def ssim(pred: torch.Tensor, real: torch.Tensor) -> float:
    """Mean SSIM (Gaussian window 7, sigma 1.5, per channel) of (B, 3, H, W) images in [0, 1]."""
    w = _gaussian_window()
    c1, c2 = 0.01**2, 0.03**2

    def blur(x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, w, padding=3, groups=3)

    mu_p, mu_r = blur(pred), blur(real)
    var_p = blur(pred * pred) - mu_p**2
    var_r = blur(real * real) - mu_r**2
    cov = blur(pred * real) - mu_p * mu_r
    s = ((2 * mu_p * mu_r + c1) * (2 * cov + c2)) / ((mu_p**2 + mu_r**2 + c1) * (var_p + var_r + c2))
    return float(s.mean())


def moving_mask(real_t: torch.Tensor, real_0: torch.Tensor, threshold: float = 0.1) -> torch.Tensor:
    return ((real_t - real_0).abs().sum(dim=-3, keepdim=True) > threshold)


def horizon_metrics(pred: torch.Tensor, real: torch.Tensor) -> dict[str, list[float]]:
    """pred, real: (B, K+1, 3, H, W) with frame 0 the shared first frame; metrics for k = 1..K."""
    out: dict[str, list[float]] = {"psnr": [], "ssim": [], "psnr_moving": []}
    for k in range(1, real.shape[1]):
        out["psnr"].append(psnr(pred[:, k], real[:, k]))
        out["ssim"].append(ssim(pred[:, k], real[:, k]))
        out["psnr_moving"].append(psnr(pred[:, k], real[:, k], moving_mask(real[:, k], real[:, 0])))
    return out
