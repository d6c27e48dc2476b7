"""Flow matching for action chunks: ã = ρ·a + (1−ρ)·ε, velocity target a − ε, Euler sampling from noise.

ρ = 1 is the clean chunk. Training draws ρ from a Beta schedule that puts most mass on noisy ρ (π0's
choice: the hard, low-ρ part of the path decides the mode, the end is nearly deterministic).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

RHO_MAX = 0.999  # never train at exactly clean input: the target velocity is still defined but unused


def sample_rho(batch: int, alpha: float = 1.5, beta: float = 1.0) -> torch.Tensor:
    """ρ = RHO_MAX · (1 − u), u ~ Beta(alpha, beta): noise level u skewed toward 1 (mostly noisy inputs).

    Draws from torch's global generator, whose state the trainer checkpoints, so a resumed run repeats.
    """
    u = torch.distributions.Beta(torch.tensor(float(alpha)), torch.tensor(float(beta))).sample((batch,))
    return RHO_MAX * (1.0 - u)


def training_draws(actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(ρ (B,), noise like `actions`) for one flow-matching step: drawn on the CPU's global generator (the one
    the trainer checkpoints) in that order, then moved to the actions' device, so every device sees the same."""
    rho = sample_rho(len(actions))
    noise = torch.randn(actions.shape, dtype=actions.dtype)
    return rho.to(actions.device), noise.to(actions.device)


def noisy_chunk(actions: torch.Tensor, rho: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(ã, target velocity) for clean chunks (B, H, A), ρ (B,), noise like actions."""
    r = rho.view(-1, *([1] * (actions.dim() - 1)))
    return r * actions + (1.0 - r) * noise, actions - noise


@torch.no_grad()
def euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], shape: tuple[int, ...],
                 steps: int = 10, generator: torch.Generator | None = None, noise: torch.Tensor | None = None,
                 device: torch.device | str = "cpu") -> torch.Tensor:
    """Integrate dã/dρ = v(ã, ρ) from ρ = 0 (pure noise) to ρ = 1 in `steps` equal Euler steps on `device`
    (the noise is drawn on the CPU generator, so it is the same on every device)."""
    x = (torch.randn(shape, generator=generator) if noise is None else noise.clone()).to(device)
    dt = 1.0 / steps
    for i in range(steps):
        rho = torch.full((shape[0],), i * dt, device=device)
        x = x + dt * velocity(x, rho)
    return x
