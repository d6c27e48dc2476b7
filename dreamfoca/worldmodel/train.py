"""Training and rollout of the video model on cached V features (frozen-encoder features, never re-encoded)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dreamfoca.tracking import Track
from dreamfoca.training import RESUME_EVERY, Optimisation, fit
from dreamfoca.worldmodel.model import VideoModel


@dataclass
class LatentEpisode:
    """Standardised V features of one episode: (T, 2, C, h, w) for (agentview, wrist), its prompt, and the
    instruction grounding maps of its first frame (2, G, h, w), or None for a model without grounding."""

    latents: torch.Tensor
    prompt: str
    grounding: torch.Tensor | None = None


def chunk_targets(length: int, start: int, keyframes: int, stride: int) -> np.ndarray:
    """Indices of the K keyframes after `start`, held at the last frame past the episode end."""
    return np.minimum(start + stride * np.arange(1, keyframes + 1), length - 1)


def make_batch(episodes: list[LatentEpisode], model: VideoModel, batch: int, rng: np.random.Generator,
               text_dropout: float = 0.1, cond_noise: float = 0.3, extra: list[LatentEpisode] | None = None,
               extra_share: float = 0.0):
    """(z0, residual targets, prompts, conditioning noise, grounding maps or None); a dropped prompt (None)
    drops its grounding maps too (zeros), so the unconditional branch of guidance knows no instruction.

    With `extra`, round(`extra_share` x batch) of the samples come from those episodes, the rest from
    `episodes` (without, the draws are exactly those of a batch from `episodes` alone)."""
    cfg = model.cfg
    g = cfg.grounding_channels
    n_extra = round(extra_share * batch) if extra else 0
    if g and any(ep.grounding is None for ep in [*episodes, *(extra or [])]):
        raise ValueError("the video model reads grounding maps but some episodes have none; "
                         "build them with grounding.instruction_maps")
    chosen = [episodes[e] for e in rng.integers(0, len(episodes), batch - n_extra)]
    if n_extra:
        chosen += [extra[e] for e in rng.integers(0, len(extra), n_extra)]
    z0s, targets, prompts, sigmas, maps = [], [], [], [], []
    for ep in chosen:
        t = int(rng.integers(0, len(ep.latents)))
        idx = chunk_targets(len(ep.latents), t, cfg.keyframes, cfg.stride)
        z0s.append(ep.latents[t])
        targets.append(ep.latents[idx].transpose(0, 1) - ep.latents[t][:, None])
        keep_text = rng.random() >= text_dropout
        prompts.append(ep.prompt if keep_text else None)
        sigmas.append(rng.uniform(0, cond_noise) if rng.random() < 0.5 else 0.0)
        if g:
            maps.append(ep.grounding if keep_text else torch.zeros_like(ep.grounding))
    z0 = torch.stack(z0s)
    sigma = torch.tensor(sigmas, dtype=torch.float32)
    z0 = z0 + sigma[:, None, None, None, None] * torch.randn_like(z0)
    return z0, torch.stack(targets), prompts, sigma, (torch.stack(maps) if g else None)


def encode_prompts(model: VideoModel, prompts: list[str | None]) -> torch.Tensor:
    have = [p for p in prompts if p is not None]
    emb = model.text.encode(have) if have else None
    out, j = [], 0
    for p in prompts:
        if p is None:
            out.append(model.null_text)
        else:
            out.append(emb[j])
            j += 1
    return torch.stack(out)


def motion_weights(residual: torch.Tensor, weight: float) -> torch.Tensor:
    """Per-cell loss weights (B, 2, K, 1, h, w): 1 + `weight` x the cell's change from the first frame (mean |r|
    over channels) relative to the mean change of that keyframe's cells, so the few cells where the gripper and
    the moved object are count as much as the static table around them."""
    change = residual.abs().mean(dim=3, keepdim=True)
    return 1.0 + weight * change / (change.mean(dim=(-2, -1), keepdim=True) + 1e-6)


def flow_loss(model: VideoModel, z0, residual, prompts, sigma, grounding=None,
              gen: torch.Generator | None = None, motion_weight: float = 0.0) -> torch.Tensor:
    """The clean-sample flow-matching loss of a batch; with `motion_weight` > 0, weighted toward the moving
    cells (`motion_weights`, normalised so the weights average to 1)."""
    b = z0.shape[0]
    tau = torch.rand(b, generator=gen).to(z0.device)  # drawn on the CPU (the checkpointed generator)
    eps = torch.randn(residual.shape, generator=gen).to(z0.device)
    t = tau[:, None, None, None, None, None]
    x_tau = t * residual + (1 - t) * eps
    pred = model(x_tau, tau, z0, encode_prompts(model, prompts), sigma, grounding)
    if not motion_weight:
        return torch.nn.functional.mse_loss(pred, residual)
    w = motion_weights(residual, motion_weight)
    return ((pred - residual) ** 2 * w).mean() / w.mean()


def train_video_model(model: VideoModel, episodes: list[LatentEpisode], steps: int, batch: int, lr: float,
                      seed: int, log: Callable[[str], None] | None = None,
                      desc: str = "video model", track: Track | None = None, device: str = "cpu",
                      state_path: Path | None = None, checkpoint_every: int = RESUME_EVERY,
                      motion_weight: float = 0.0, extra: list[LatentEpisode] | None = None,
                      extra_share: float = 0.0) -> list[float]:
    """Train the video model's trainable parameters in place (flow matching on keyframe residuals, weighted
    toward moving cells by `motion_weight`; `extra_share` of every minibatch from the `extra` episodes). With
    `state_path` it resumes from (and keeps) a resume state there, written every `checkpoint_every` steps and
    every `RESUME_SECONDS`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def objective(b) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = flow_loss(model, *b, motion_weight=motion_weight)
        return loss, {"loss": loss}

    opt = Optimisation(steps=steps, lr=lr, schedule="one_cycle", warmup=0.1, clip=1.0, fused=False,
                       checkpoint_every=checkpoint_every)

    def batches(r: np.random.Generator):
        return make_batch(episodes, model, batch, r, extra=extra, extra_share=extra_share)

    history = fit(model, objective, batches, opt, rng, state_path=state_path, desc=desc, log=log, track=track,
                  hint="lower the video model's learning rate", device=device)
    return history["loss"]


@torch.no_grad()
def validation_loss(model: VideoModel, episodes: list[LatentEpisode], batches: int = 4, batch: int = 32,
                    seed: int = 123) -> float:
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    model.eval()
    vals = [flow_loss(model, *make_batch(episodes, model, batch, rng, text_dropout=0.0, cond_noise=0.0), gen=gen)
            for _ in range(batches)]
    return float(torch.stack(vals).mean())


@torch.no_grad()
def rollout(model: VideoModel, z0: torch.Tensor, prompts: list[str], keyframes: int, steps: int = 8,
            guidance: float = 1.0, seed: int = 0, grounding: torch.Tensor | None = None) -> torch.Tensor:
    """Chain chunks until `keyframes` future keyframes exist: (B, 2, 1 + keyframes, C, h, w) incl. the first.

    `grounding` (B, 2, G, h, w): the first frame's instruction maps, used for every chunk. Computed on the
    model's device, returned on z0's; the noise comes from a CPU generator, the same on every device."""
    if model.cfg.grounding_channels and grounding is None:
        raise ValueError("this video model reads grounding maps; pass rollout(..., grounding=instruction_maps(...))")
    gen = torch.Generator().manual_seed(seed)
    device, back = next(model.parameters()).device, z0.device
    z0 = z0.to(device)
    grounding = None if grounding is None else grounding.to(device)
    frames = [z0[:, :, None]]
    current, have = z0, 0
    while have < keyframes:
        chunk = model.sample(current, prompts, steps=steps, guidance=guidance, generator=gen, grounding=grounding)
        frames.append(chunk)
        have += chunk.shape[2]
        current = chunk[:, :, -1]
    return torch.cat(frames, dim=2)[:, :, : 1 + keyframes].to(back)
