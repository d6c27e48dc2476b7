"""Load a LeRobot checkpoint (`pretrained_model/`) the way `lerobot-eval` does, as a batched chunk planner.

Observations go through LeRobot's own `preprocess_observation` and the checkpoint's saved pre/post
processors (normalisation, device), so the peer sees exactly what `lerobot-eval` would feed it. A plan is
the first `n_action_steps` of `predict_action_chunk`, which is what `select_action`'s action queue executes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dreamfoca.errors import UserFacingError
from dreamfoca.interop.env_config import DreamfocaEnv
from dreamfoca.sim.env import CAMERAS


class PeerCheckpointError(UserFacingError, ValueError):
    """A LeRobot checkpoint directory that cannot be used; the message names the fix."""


class LeRobotPlanner:
    """Callable `(observations, instructions) -> (B, n_action_steps, 4)` actions, for `eval.rollout.run_lockstep`."""

    def __init__(self, pretrained_dir: Path | str, image_size: int, device: str = "cpu"):
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        path = Path(pretrained_dir)
        if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
            raise PeerCheckpointError(f"{path} is not a LeRobot pretrained_model directory (config.json and "
                                      f"model.safetensors); point at <lerobot-train output>/checkpoints/last/"
                                      f"pretrained_model or rerun stage=peer force=true")
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.pretrained_path = path
        cfg.device = device
        if getattr(cfg, "temporal_ensemble_coeff", None) is not None:
            raise PeerCheckpointError(f"{path}: temporal ensembling re-plans every step; lockstep evaluation "
                                      f"executes n_action_steps per chunk; train with temporal_ensemble_coeff=null")
        self.policy = make_policy(cfg, env_cfg=DreamfocaEnv(image_size=image_size))
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(
            policy_cfg=cfg, pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}})
        self.n_action_steps = int(getattr(cfg, "n_action_steps", 1))

    @torch.inference_mode()
    def __call__(self, observations: list[dict], instructions: list[str]) -> np.ndarray:
        from lerobot.envs.utils import preprocess_observation

        raw = {"pixels": {c: np.stack([o["pixels"][c] for o in observations]) for c in CAMERAS},
               "agent_pos": np.stack([o["agent_pos"] for o in observations])}
        batch = preprocess_observation(raw)
        batch["task"] = list(instructions)
        batch = self.pre(batch)
        chunk = self.policy.predict_action_chunk(batch)[:, : self.n_action_steps]
        return self.post(chunk).float().cpu().numpy()
