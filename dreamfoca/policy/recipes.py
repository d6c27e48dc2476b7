"""What every policy stage does around the loop: load its data, build or adapt the VLA, train, save.

Every adaptation stage starts from the base VLA (`policy.init=pretrained`) or from random init (`scratch`) and
trains with the same loop, optimiser, schedule, batch and step count, so compared methods differ only in their
data, tokens and losses. FOCA's tokens and heads are new parameters added on top of the base.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dreamfoca.artifacts import Demos, PolicyArtifact, Synthetic
from dreamfoca.atomic import write_json_atomic
from dreamfoca.distributed import world
from dreamfoca.eval.plots import loss_curves
from dreamfoca.policy.checkpoint import adapt_from, save_policy
from dreamfoca.policy.configuration import FocaConfig, PolicyConfig, Terms
from dreamfoca.policy.data import Mixture, PolicyData, load_policy_data
from dreamfoca.policy.model import VLA
from dreamfoca.policy.train import policy_optimisation, train_policy
from dreamfoca.tracking import Track
from dreamfoca.training import parameter_sync_error
from dreamfoca.vision.encoder import CheckpointError, FrozenVision

OUTPUTS = ("policy.pt", "metrics.json", "loss.png")


def base_policy(inputs: dict[str, Path], init: str) -> Path | None:
    """The base VLA's checkpoint (stage `pretrain_policy`) when adapting from it (`policy.init=pretrained`), else
    None (random init)."""
    return PolicyArtifact(inputs["pretrain_policy"]).path if init == "pretrained" else None


def set_state_stats(model: torch.nn.Module, data: PolicyData) -> None:
    """Proprio normalisation (`state_mean` / `state_std` buffers) from the training data; a base VLA's stats
    travel with its checkpoint."""
    model.state_mean.copy_(data.state.mean(0))
    model.state_std.copy_(data.state.std(0).clamp_min(1e-3))


def initial_model(cfg: PolicyConfig, base: Path | None, data: PolicyData | None) -> VLA:
    """The VLA to adapt: `cfg` on the base VLA's weights (`base`: its policy.pt), or from scratch with the proprio
    statistics of `data` (action-labelled)."""
    if base is not None:
        model, _ = adapt_from(base, cfg)
        return model
    model = VLA(cfg)
    if data is None or data.state is None:
        raise CheckpointError("policy.init=scratch needs action-labelled data for its state statistics")
    set_state_stats(model, data)
    return model


class PolicyInputs:
    """A policy stage's view of its data: V and the feature cache, and loaders of the datasets it trains on."""

    def __init__(self, vision: FrozenVision, vision_hash: str, feature_cache: Path):
        self.vision, self.vision_hash, self.feature_cache = vision, vision_hash, feature_cache

    def dataset(self, root: Path, **kwargs) -> PolicyData:
        """A LeRobot dataset on V's cached features (`load_policy_data`'s options)."""
        return load_policy_data(root, self.vision, self.vision_hash, self.feature_cache, **kwargs)

    def demos(self, demos: Demos, regime: int, terms: Terms) -> PolicyData:
        """The regime's demos with actions (and interaction boxes when the explicit loss is on)."""
        return self.dataset(demos.dataset, episodes=demos.regime(regime), need_actions=True,
                            need_roi=terms.explicit)

    def videos(self, synthetic: Synthetic, terms: Terms, episodes: list[int] | None = None) -> PolicyData:
        """The synthesize stage's kept videos (no actions, no state): all, or those `episodes`."""
        return self.dataset(synthetic.require_kept().dataset, episodes=episodes, need_actions=False,
                            need_roi=terms.explicit)

    def cotrain(self, real: PolicyData, videos: PolicyData, fraction: float) -> PolicyData | Mixture:
        """Minibatches with `fraction` of their rows from the videos (FOCA terms only: they carry no actions)."""
        return Mixture([real, videos], [1.0 - fraction, fraction]) if fraction > 0 else real


def train_and_save(out_dir: Path, name: str, model: VLA, data: PolicyData | Mixture, terms: Terms,
                   foca: FocaConfig | None, steps: int, lr: float, batch: int, seed: int, checkpoint_every: int,
                   extra: dict, logger: logging.Logger, track: Track | None, device: str = "cpu",
                   anchor: float | None = None) -> None:
    """Train (resumable from `train_state.pt`) on `device`, then write policy.pt, loss.png and metrics.json;
    `anchor`: the pull toward the starting weights (`policy_optimisation`)."""
    rank, size = world()
    opt = policy_optimisation(steps, lr, checkpoint_every, anchor=anchor)
    state_path = out_dir / "train_state.pt"
    total = sum(p.numel() for p in model.parameters())
    start = time.time()
    history = train_policy(model, data, opt, batch, seed, terms, foca, state_path, log=logger.info,
                           desc=f"{name} ({terms.label})", track=track, device=device)
    seconds = time.time() - start
    sync = parameter_sync_error(model)
    if rank != 0:
        return
    losses = sorted(terms)
    model_hash = save_policy(out_dir / "policy.pt", model, extra={**extra, "losses": losses})
    loss_curves(history, out_dir / "loss.png", f"{name}: {terms.label}")
    foca_names = set(model.foca_parameter_names())
    write_json_atomic(out_dir / "metrics.json", {
        **extra, "losses": losses, "steps": steps, "batch": batch, "train_seconds": round(seconds, 1),
        "samples_per_second": round(steps * batch * size / max(seconds, 1e-9), 1),
        "final_loss": {k: float(np.mean(v[-50:])) for k, v in history.items()},
        "parameters": total, "foca_parameters": sum(p.numel() for n, p in model.named_parameters() if n in foca_names),
        "train_frames": data.frames, "train_episodes": data.episodes, "model_hash": model_hash,
        "world_size": size, "ddp_param_max_abs_diff": sync,
    })
    state_path.unlink(missing_ok=True)  # the finished policy supersedes the resume state


def adaptation_needs(*base: str, scratch_extra: tuple[str, ...] = ()) -> Callable:
    """A rule's needs: the base VLA when adapting from it; from scratch, whatever else the stage then needs."""
    def needs(cfg) -> tuple[str, ...]:
        return (*base, "pretrain_policy") if cfg.policy.init == "pretrained" else (*base, *scratch_extra)
    return needs
