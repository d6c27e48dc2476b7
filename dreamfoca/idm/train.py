"""IDM training on action-labelled episodes (play + the regime's demos) and its held-out action error."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch
from tqdm import tqdm

from dreamfoca.idm.model import InverseDynamics
from dreamfoca.policy.data import PolicyData, sample_frames
from dreamfoca.policy.train import TrainSpec, lr_lambda
from dreamfoca.tracking import Track


def idm_batch(data: PolicyData, batch: int, horizon: int, rng: np.random.Generator):
    """Frame pairs (t, min(t+H, last)) with a_t..a_{t+H-1}, masked past the episode end."""
    ep, t = sample_frames(data, batch, rng)
    last = data.ends[ep] - 1
    pair = torch.stack([data.grids[t], data.grids[np.minimum(t + horizon, last)]], dim=1)
    idx = t[:, None] + np.arange(horizon)[None]
    valid = torch.from_numpy(idx < data.ends[ep][:, None])
    return pair, data.action[np.minimum(idx, last[:, None])], valid, data.state[t]


def train_idm(model: InverseDynamics, data: PolicyData, spec: TrainSpec, log: Callable[[str], None] = print,
              track: Track | None = None) -> list[float]:
    torch.manual_seed(spec.seed)
    rng = np.random.default_rng(spec.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=spec.lr, weight_decay=spec.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(spec))
    losses: list[float] = []
    start = time.time()
    model.train()
    bar = tqdm(range(spec.steps), desc="idm")
    for step in bar:
        loss = model.loss(*idm_batch(data, spec.batch, model.cfg.horizon, rng))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if track is not None:
            track(step, {"loss": losses[-1], "lr": sched.get_last_lr()[0]})
        if step % spec.log_every == 0 or step == spec.steps - 1:
            bar.set_postfix_str(f"loss {np.mean(losses[-50:]):.4f}", refresh=False)
            log(f"idm step {step} loss {np.mean(losses[-50:]):.4f} ({time.time() - start:.0f}s)")
    model.eval()
    return losses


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
