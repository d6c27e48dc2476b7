"""Held-out evaluation of a video model: metrics per horizon against real episodes, and the instruction swap test.

Episodes are fresh expert runs (`data.heldout`), each conditioned on its real first frame and prompt.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from dreamfoca.annotate.caption import conditioning_prompt
from dreamfoca.data.grounder import gripper_centroids
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS
from dreamfoca.vision.encoder import FrozenVision, to_tensor, to_uint8
from dreamfoca.worldmodel.critic import Critic
from dreamfoca.worldmodel.decoding import decode_rollout
from dreamfoca.worldmodel.grounding import episode_maps
from dreamfoca.worldmodel.metrics import horizon_metrics
from dreamfoca.worldmodel.model import Sampling, VideoModel
from dreamfoca.worldmodel.track import HAND_SCALE, first_gripper, motion_features, track_points, with_hand
from dreamfoca.worldmodel.train import LatentEpisode, planned_track, rollout

LOCATED = 0.125  # a generated gripper is where the real one is within one latent cell (1/8 of the image)


def gripper_agreement(p: np.ndarray, r: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame, from the gripper's centroids (`gripper_centroids`) in a predicted and a real agentview video,
    where the real frame shows the gripper: `found` 1.0 when the predicted frame shows one too, `located` 1.0 when
    that one's centroid is within `LOCATED` of the real one's; 0.0 otherwise, NaN for both where the real frame
    does not show it."""
    shown, seen = ~np.isnan(r[:, 0]), ~np.isnan(p[:, 0])
    near = np.nan_to_num(np.linalg.norm(p - r, axis=1), nan=np.inf) <= LOCATED
    return {"found": np.where(shown, seen, np.nan), "located": np.where(shown, seen & near, np.nan)}


@torch.no_grad()
def evaluate_heldout(models: dict[str, VideoModel], vision: FrozenVision, episodes, keyframes: int, stride: int,
                     sampling: Sampling, seed: int, composite: float | None = None,
                     recorded_track: bool = False) -> tuple[dict, dict]:
    """Per model: metrics per horizon averaged over episodes and views; plus decoded videos of episode 0
    (composited onto the real first frame with a `composite` threshold, see `decoding`). With `recorded_track`
    a model with a track follows the episode's recorded one (its real keyframes' gripper centroids) instead of
    its regressor's: how faithfully it draws the gripper where it is told. Every model samples as `sampling`
    says (`VideoModel.sample`; a model without a track ignores its track guidance).

    `psnr`, `ssim` and `psnr_moving` average both views; `psnr_agentview`, `ssim_wrist`, ... are one view's.
    `gripper_found` / `gripper_located` (per horizon) and their `_share` (all keyframes) are agentview-only: of
    the keyframes whose real frame shows the gripper (to the grounder), the share where the predicted frame shows
    it too, and shows it where the real one is (`gripper_agreement`). `gripper_located_per_episode` is that share
    per episode of `episodes`, in their order (None for an episode too short to score or whose real frames never
    show the gripper), for paired comparisons of two models on the same episodes."""
    per_model: dict[str, dict[str, list[list[float]]]] = {m: {} for m in [*models, "copy_first_frame"]}
    grip_counts = {m: {"found": 0, "located": 0} for m in per_model}
    located_per_episode: dict[str, list[float | None]] = {m: [] for m in per_model}
    grip_real = 0
    previews: dict[str, np.ndarray] = {}
    for i, (ep, prompt, sections) in enumerate(episodes):
        k = min(keyframes, (len(ep) - 1) // stride)
        if k < 1:
            for name in per_model:
                located_per_episode[name].append(None)
            continue
        idx = np.arange(k + 1) * stride
        real = torch.stack([to_tensor(ep.images[c][idx]) for c in CAMERAS], dim=1)  # (K+1, 2, 3, H, W)
        z0 = torch.stack([vision.encode(real[:1, v]) for v in range(2)], dim=1)  # (1, 2, C, h, w)
        preds = {"copy_first_frame": real[:1].expand(k + 1, -1, -1, -1, -1)}
        maps = episode_maps(ep, ep.instruction, z0.shape[-1])[None]
        first_grip = first_gripper(ep.images[CAMERAS[0]][:1])  # once per episode, for every model
        real_grip = gripper_centroids(to_uint8(real[1:, 0]))
        motion = motion_features(sections)[None] if any(m.cfg.motion for m in models.values()) else None
        for name, model in models.items():
            hand = model.cfg.hand
            gripper = with_hand(first_grip, ep.state[:1] if hand else None)
            given = None
            if recorded_track and model.cfg.track:
                given = with_hand(torch.from_numpy(real_grip), ep.state[idx[1:]] if hand else None)[None]
            lat = rollout(model, z0, [prompt], keyframes=k, sampling=sampling, seed=seed + i, grounding=maps,
                          gripper=gripper, given_track=given, motion=motion)[0]
            decoded = torch.stack([decode_rollout(vision, lat[v], real[0, v], composite) for v in range(2)], dim=1)
            decoded[0] = real[0]  # frame 0 is the given real frame
            preds[name] = decoded
        grip_real += int((~np.isnan(real_grip[:, 0])).sum())
        pad = [np.nan] * (keyframes - k)
        for name, pred in preds.items():
            for v, cam in enumerate(CAMERAS):
                m = horizon_metrics(pred[None, :, v], real[None, :, v])
                for key, values in m.items():
                    padded = values + [np.nan] * (keyframes - len(values))
                    per_model[name].setdefault(key, []).append(padded)  # both views
                    per_model[name].setdefault(f"{key}_{cam}", []).append(padded)  # this view alone
            agree = gripper_agreement(gripper_centroids(to_uint8(pred[1:, 0])), real_grip)
            for key, per_frame in agree.items():
                grip_counts[name][key] += int(np.nansum(per_frame))
                per_model[name].setdefault(f"gripper_{key}", []).append(per_frame.tolist() + pad)
            shown = ~np.isnan(agree["located"])
            located_per_episode[name].append(round(float(agree["located"][shown].mean()), 4) if shown.any() else None)
            if i == 0:
                previews[name] = to_uint8(pred[:, 0])
        if i == 0:
            previews["real"] = to_uint8(real[:, 0])
    with warnings.catch_warnings():  # a horizon no episode reaches (or where no real frame shows the gripper)
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = {name: {key: np.nanmean(np.array(v, dtype=np.float64), axis=0).round(3).tolist()
                          for key, v in mets.items()} for name, mets in per_model.items()}
    for name in summary:
        for key, n in grip_counts[name].items():
            summary[name][f"gripper_{key}_share"] = round(n / grip_real, 3) if grip_real else None
        summary[name]["gripper_located_per_episode"] = located_per_episode[name]
    return summary, previews


def _regressed_tracks(model: VideoModel, episodes: list[LatentEpisode], keyframes: int | None):
    """Per episode long enough, (predicted, real) tracks of its first `keyframes` keyframes (default one chunk):
    the regressor's plan as `rollout` follows it (`planned_track`)."""
    stride = model.cfg.stride
    for ep in episodes:
        k = min(keyframes or model.cfg.keyframes, (len(ep.latents) - 1) // stride)
        if k < 1:
            continue
        grounding = None if ep.grounding is None else ep.grounding[None]
        motion = ep.motion[None] if model.cfg.motion else None
        plan = planned_track(model, ep.latents[:1], model.text_embedding([ep.prompt], 1), grounding, ep.gripper[:1],
                             k, motion)
        yield plan[0, :k], ep.gripper[stride * np.arange(1, k + 1)]


@torch.no_grad()
def track_located(model: VideoModel, episodes: list[LatentEpisode], keyframes: int | None = None) -> float | None:
    """The track regressor alone (`_regressed_tracks`): of the first `keyframes` keyframes of each episode
    (default one chunk; fewer in an episode that ends first) whose real frame shows the gripper, the share where
    the predicted centroid is within `LOCATED` of the real one; None when no keyframe shows it."""
    hits, shown = 0, 0
    for pred, real in _regressed_tracks(model, episodes, keyframes):
        seen = ~torch.isnan(real[:, 0])
        hits += int((torch.linalg.norm(pred[:, :2] - real[:, :2], dim=-1)[seen] <= LOCATED).sum())
        shown += int(seen.sum())
    return round(hits / shown, 3) if shown else None


@torch.no_grad()
def track_hand_height_error(model: VideoModel, episodes: list[LatentEpisode],
                            keyframes: int | None = None) -> float | None:
    """A hand track's regressor alone (`_regressed_tracks`): the mean absolute error of its hand height over the
    first `keyframes` keyframes of each episode, in cm; None for a track without the hand."""
    if not model.cfg.hand:
        return None
    errors = [(pred[:, 4] - real[:, 4]).abs() for pred, real in _regressed_tracks(model, episodes, keyframes)]
    return round(100 * float(torch.cat(errors).mean()) / HAND_SCALE, 2) if errors else None


def heldout_latents(episodes, vision: FrozenVision, hand: bool = False, motion: bool = False) -> list[LatentEpisode]:
    """Recorded (`data.heldout`) episodes as LatentEpisodes: V features of both views, the prompt, the grounding
    maps of the instruction on the first frame and the track in every frame (the gripper's centroids, with
    `hand` followed by the hand's recorded states), with `motion` the motion the episode's sections state."""
    out = []
    for ep, prompt, sections in episodes:
        latents = torch.stack([vision.encode_uint8(ep.images[cam]) for cam in CAMERAS], 1)
        out.append(LatentEpisode(latents, prompt, episode_maps(ep, ep.instruction, latents.shape[-1]),
                                 track_points(ep.images[CAMERAS[0]], ep.state if hand else None),
                                 motion_features(sections) if motion else None))
    return out


SWAP_MAX_KEYFRAMES = 64  # the swap test rolls out whole episodes (long tasks: ~50 keyframes)


def swap_alternative(task_name: str) -> str | None:
    """Another target task in the same scene (same first frame, different instruction) for the swap test."""
    task = TARGET_TASKS[task_name]
    others = [t for t in TARGET_TASKS.values() if t.scene == task.scene and t.name != task_name]
    return others[0].instruction if others else None


@torch.no_grad()
def swap_test(model: VideoModel, vision: FrozenVision, episodes, critic: Critic, keyframes: int, stride: int,
              sampling: Sampling, seed: int, composite: float | None = None) -> dict:
    """Same real first frame, own vs another instruction: do the videos differ and follow their own text?

    Each video is judged on both instructions; `instruction_margin` is the mean, over both videos of every
    pair, of (score on the instruction it was given - score on the other one): > 0 when the text decides."""
    own_scores, alt_scores, cross_scores, alt_cross_scores, diffs = [], [], [], [], []
    for i, (ep, prompt, sections) in enumerate(episodes):
        alt = swap_alternative(ep.task_name)
        if alt is None:
            continue
        horizon = min(keyframes, -(-(len(ep) - 1) // stride))  # the whole episode: goals are judged at its end
        scene = SCENES[TARGET_TASKS[ep.task_name].scene]
        real0 = torch.stack([to_tensor(ep.images[c][:1]) for c in CAMERAS], dim=1)
        z0 = torch.stack([vision.encode(real0[:, v]) for v in range(2)], dim=1)
        gripper = track_points(ep.images[CAMERAS[0]][:1], ep.state[:1] if model.cfg.hand else None)
        videos = {}
        for name, instruction in (("own", ep.instruction), ("alt", alt)):
            text = prompt if name == "own" else conditioning_prompt(alt, sections)
            maps = episode_maps(ep, instruction, z0.shape[-1])[None]
            # the same style either way; the described timing is the own task's (unknown to the alternative where
            # the regressor can be told so)
            motion = motion_features(sections, style=name == "alt" and model.cfg.partial_motion)[None] \
                if model.cfg.motion else None
            lat = rollout(model, z0, [text], keyframes=horizon, sampling=sampling, seed=seed + i, grounding=maps,
                          gripper=gripper, motion=motion)[0]
            videos[name] = to_uint8(decode_rollout(vision, lat[0], real0[0, 0], composite))
        own_scores.append(critic.instruction_score(videos["own"], ep.instruction, scene))
        alt_scores.append(critic.instruction_score(videos["alt"], alt, scene))
        cross_scores.append(critic.instruction_score(videos["own"], alt, scene))
        alt_cross_scores.append(critic.instruction_score(videos["alt"], ep.instruction, scene))
        diffs.append(float(np.abs(videos["own"][-1].astype(float) - videos["alt"][-1].astype(float)).mean()))
    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    margins = [o - c for o, c in zip(own_scores, cross_scores, strict=True)] + \
              [a - c for a, c in zip(alt_scores, alt_cross_scores, strict=True)]
    return {"pairs": len(own_scores), "own_instruction_score": mean(own_scores),
            "swapped_instruction_score": mean(alt_scores), "own_video_on_swapped_instruction": mean(cross_scores),
            "swapped_video_on_own_instruction": mean(alt_cross_scores), "instruction_margin": mean(margins),
            "final_frame_mean_abs_diff": mean(diffs)}
