"""Policy checkpoints (config + weights + provenance) and building an adapted policy from the base VLA."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from dreamfoca.policy.model import VLA, PolicyConfig
from dreamfoca.vision.encoder import CheckpointError, load_module, save_checkpoint


def save_policy(path: Path, model: VLA, extra: dict | None = None) -> str:
    return save_checkpoint(path, "policy", asdict(model.cfg), model.state_dict(), extra)


def load_policy(path: Path) -> tuple[VLA, dict]:
    model, extra = load_module(path, "policy", lambda cfg: VLA(PolicyConfig(**cfg)))
    return model, extra


def adapt_from(base_path: Path, cfg: PolicyConfig) -> tuple[VLA, dict]:
    """A VLA with `cfg` (FOCA tokens/heads possibly added) whose shared parameters come from `base_path`.

    Only FOCA's new parameters may be missing from the base; anything else is an architecture mismatch.
    """
    base, extra = load_policy(base_path)
    model = VLA(cfg)
    result = model.load_state_dict(base.state_dict(), strict=False)
    new = set(model.foca_parameter_names())
    stray = [k for k in result.missing_keys if k not in new]
    if stray or result.unexpected_keys:
        raise CheckpointError(f"base policy {base_path} does not match this architecture (missing {stray[:4]}, "
                              f"unexpected {result.unexpected_keys[:4]}); the policy.* sizes must equal the "
                              f"base's, or rerun stage=pretrain_policy force=true")
    return model, extra
