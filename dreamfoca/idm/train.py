"""IDM training on action-labelled episodes (play + the regime's demos) and its held-out action error."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dreamfoca.idm.model import InverseDynamics
from dreamfoca.policy.data import PolicyData, sample_frames
from dreamfoca.sim.env import MAX_DELTA
from dreamfoca.tracking import Track
from dreamfoca.training import RESUME_EVERY, Optimisation, fit

DEGRADED_SHARE = 0.5  # of the pairs of a minibatch, when degraded frames are given: those read from them


def idm_batch(data: PolicyData, batch: int, horizon: int, rng: np.random.Generator,
              degraded: torch.Tensor | None = None):
    """Frame pairs (t, min(t+H, last)) with a_t..a_{t+H-1}, masked past the episode end. With `degraded` (V
    features of the same frames, degraded: aligned with `data.grids`), `DEGRADED_SHARE` of the pairs are read
    from it, both frames of a pair alike; without, the draws are exactly those of a batch without it."""
    ep, t = sample_frames(data, batch, rng)
    last = data.ends[ep] - 1
    t2 = np.minimum(t + horizon, last)
    pair = torch.stack([data.grids[t], data.grids[t2]], dim=1)
    if degraded is not None:
        use = torch.from_numpy(rng.random(batch) < DEGRADED_SHARE)[:, None, None, None, None, None]
        pair = torch.where(use, torch.stack([degraded[t], degraded[t2]], dim=1), pair)
    idx = t[:, None] + np.arange(horizon)[None]
    valid = torch.from_numpy(idx < data.ends[ep][:, None])
    return pair, data.action[np.minimum(idx, last[:, None])], valid, data.state[t]


def follow_gain(data: PolicyData) -> float:
    """How far the hand moves per metre of commanded displacement (`MAX_DELTA` · action) in the recorded episodes:
    the least-squares slope over every consecutive pair of frames within an episode. The position actuators lag,
    so it is below 1, and state-derived labels divide by it to command the motion the video shows."""
    nxt = np.arange(1, data.frames)
    within = ~np.isin(nxt, data.ends)
    t = nxt[within] - 1
    moved = (data.state[t + 1, :3] - data.state[t, :3]).double()
    commanded = data.action[t, :3].double() * MAX_DELTA
    return float((moved * commanded).sum() / (commanded * commanded).sum().clamp_min(1e-12))


def idm_optimisation(steps: int, lr: float) -> Optimisation:
    """AdamW, 5 % linear warm-up then cosine decay, gradient norm 1; a resume state every `RESUME_EVERY` steps."""
    return Optimisation(steps=steps, lr=lr, schedule="warmup_cosine", warmup=0.05, clip=1.0, fused=False,
                        checkpoint_every=RESUME_EVERY)


def train_idm(model: InverseDynamics, data: PolicyData, opt: Optimisation, batch: int, seed: int,
              log: Callable[[str], None] = print, track: Track | None = None, device: str = "cpu",
              state_path: Path | None = None, degraded: torch.Tensor | None = None) -> list[float]:
    """Train the IDM in place on frame pairs of `data` (some read from `degraded` frames, see `idm_batch`);
    returns the per-step loss. With `state_path` it resumes from (and keeps) a resume state there, so an
    interrupted training ends with the uninterrupted weights."""
    if degraded is not None and degraded.shape != data.grids.shape:
        raise ValueError(f"degraded features {tuple(degraded.shape)} are not aligned with the training frames "
                         f"{tuple(data.grids.shape)}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def objective(pairs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = model.loss(*pairs)
        return loss, {"loss": loss}

    history = fit(model, objective, lambda r: idm_batch(data, batch, model.cfg.horizon, r, degraded), opt,
                  rng, params=list(model.parameters()), state_path=state_path, desc="idm", log=log, track=track,
                  hint="lower idm.lr", device=device)
    return history["loss"]


@torch.no_grad()
def action_error(model: InverseDynamics, data: PolicyData, samples: int = 2048, seed: int = 7) -> dict[str, float]:
    """Mean |â − a| per action dim and the predicted/true magnitude ratio of the hand motion (xyz)."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    pair, actions, valid, state = idm_batch(data, samples, model.cfg.horizon, rng)
    pred = model.predict(pair, generator=gen)
    state_err = (model.predict_state(pair) - state).abs().mean(0)
    m = valid[..., None].float()
    mae = ((pred - actions).abs() * m).sum(dim=(0, 1)) / m.sum().clamp_min(1.0)
    mag_pred = (pred[..., :3].norm(dim=-1) * valid).sum()
    mag_true = (actions[..., :3].norm(dim=-1) * valid).sum()
    return {"mae_xyz": float(mae[:3].mean()), "mae_gripper": float(mae[3]),
            "magnitude_ratio_xyz": float(mag_pred / mag_true.clamp_min(1e-8)),
            "state_mae_xyz_m": float(state_err[:3].mean()), "state_mae_gap_m": float(state_err[3]),
            "gripper_sign_accuracy": float(((pred[..., 3].sign() == actions[..., 3].sign()).float() * valid).sum()
                                           / valid.sum().clamp_min(1))}
