"""What a video model's rollout of a synthesis job reads besides its first latents and prompt, and the hand path its
track regressor plans for it.

A synthesis job (a `synthesize` plan row, or a kept video's `episodes.jsonl` row) names its source demo, its
instruction and prompt, whether it is a prompt variation, and for an extra start the regime demo it borrows its
described motion from (`template_episode`). From the source demo's first frame and state and the annotations, a
model gets what it was built to read: instruction grounding maps, the track's starting point (with the hand's
state for a hand track) and the described motion (of a variation the style alone, where the model can be told so).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS
from dreamfoca.worldmodel.grounding import instruction_maps
from dreamfoca.worldmodel.model import VideoModel
from dreamfoca.worldmodel.track import HAND_SCALE, motion_features, track_points
from dreamfoca.worldmodel.train import planned_track


def described(job: dict) -> int:
    """The regime demo whose described motion and length a job follows: its source, or an extra start's
    template."""
    return job.get("template_episode", job["source_episode"])


@dataclass(frozen=True)
class RolloutInputs:
    """A model's conditioning of jobs, batch by batch (each None where the model reads no such input).

    firsts: per source episode its first RGB frame per camera (`data.first_frames`); states: its first recorded
    state (`data.first_states`; a hand track only); rows: the annotations' rows (`Annotations.rows`; a track that
    reads the described motion only)."""

    model: VideoModel
    firsts: dict[int, dict[str, np.ndarray]]
    states: dict[int, np.ndarray]
    rows: dict[int, dict]

    def grounding(self, jobs: list[dict]) -> torch.Tensor | None:
        """(B, 2, G, h, w) instruction maps of each job's first frame, for a model with grounding channels."""
        if not self.model.cfg.grounding_channels:
            return None
        return torch.stack([instruction_maps(self.firsts[j["source_episode"]], j["instruction"],
                                             SCENES[TARGET_TASKS[j["source_task"]].scene], self.model.cfg.grid)
                            for j in jobs])

    def gripper(self, jobs: list[dict]) -> torch.Tensor | None:
        """(B, 2) or with a hand track (B, 6): where each job's track starts (`track.track_points`)."""
        if not self.model.cfg.track:
            return None
        return track_points(np.stack([self.firsts[j["source_episode"]][CAMERAS[0]] for j in jobs]),
                            np.stack([self.states[j["source_episode"]] for j in jobs]) if self.model.cfg.hand
                            else None)

    def motion(self, jobs: list[dict]) -> torch.Tensor | None:
        """(B, MOTION_DIMS): the source demos' described motion (an extra start's template's); of a variation the
        style alone, where the model can be told so."""
        if not self.model.cfg.motion:
            return None
        return torch.stack([motion_features(self.rows[described(j)]["sections"],
                                            style=self.model.cfg.partial_motion and j["is_variation"])
                            for j in jobs])

    @torch.no_grad()
    def plan(self, jobs: list[dict], z0: torch.Tensor, keyframes: int) -> torch.Tensor | None:
        """(B, ceil(keyframes / K) · K, dims) on the model's device: the track the jobs' rollouts follow, as their
        track regressor plans it (`train.planned_track`, the call `rollout` makes when given none). Passed to
        `rollout(..., given_track=)` and `planned_hands`, the path a video is cached with is the one it was drawn
        along. None for a model without a track. z0 (B, 2, C, h, w) the jobs' first latents."""
        if not self.model.cfg.track:
            return None
        device = next(self.model.parameters()).device
        grounding, motion = self.grounding(jobs), self.motion(jobs)
        text = self.model.text_embedding([j["prompt"] for j in jobs], len(jobs))
        return planned_track(self.model, z0.to(device), text, None if grounding is None else grounding.to(device),
                             self.gripper(jobs).to(device), keyframes, None if motion is None else motion.to(device))

    def planned_hands(self, jobs: list[dict], z0: torch.Tensor, keyframes: int,
                      plan: torch.Tensor | None = None) -> np.ndarray:
        """(B, 1 + keyframes, 4) the hand's state (x, y, z, finger gap in metres) at each keyframe of the jobs'
        rollouts along their `plan` (computed here when not given), each first frame's recorded state first: the
        paths the videos are told to draw. A hand track only."""
        if not self.model.cfg.hand:
            raise ValueError("this video model's track carries no hand state (worldmodel.track_hand): it plans no "
                             "hand path")
        plan = self.plan(jobs, z0, keyframes) if plan is None else plan
        start = self.gripper(jobs).to(plan.device)
        hand = torch.cat([start[:, None, 2:], plan[:, :keyframes, 2:]], dim=1) / HAND_SCALE
        return hand.cpu().numpy().astype(np.float32)
