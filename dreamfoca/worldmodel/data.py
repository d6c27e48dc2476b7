"""Latent episodes for the video model: every frame encoded once by the frozen V, cached on disk.

The cache key is (dataset identity, V's checkpoint hash), so a stage that reruns, or another stage reading the
same dataset with the same V, never re-encodes. Prompts come from the one conditioning-prompt template.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dreamfoca.annotate.caption import conditioning_prompt, training_prompt
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.atomic import atomic_path
from dreamfoca.data.frames import blurred, episode_slices, load_video_frames
from dreamfoca.data.grounder import gripper_centroids
from dreamfoca.data.lerobot_io import IMAGE_KEY, numeric_column, open_dataset
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import ALL_TASKS, SCENES, TARGET_TASKS
from dreamfoca.vision.encoder import FrozenVision
from dreamfoca.worldmodel.grounding import goal_maps, instruction_maps
from dreamfoca.worldmodel.track import motion_features, with_hand
from dreamfoca.worldmodel.train import LatentEpisode


def dataset_identity(root: Path) -> str:
    info = (Path(root) / "meta" / "info.json").read_bytes()
    return hashlib.sha256(str(Path(root).resolve()).encode() + info).hexdigest()[:16]


def _cached(path: Path, make: Callable[[], list[torch.Tensor]]) -> list[torch.Tensor]:
    """`make()`'s per-episode tensors, computed once and kept atomically at `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        return torch.load(path)
    tensors = make()
    with atomic_path(path) as tmp:
        torch.save(tensors, tmp)
    return tensors


def encoded_dataset(root: Path, vision: FrozenVision, vision_hash: str, cache_dir: Path,
                    blur: float | None = None) -> list[torch.Tensor]:
    """Per episode, standardised V features (T, 2, C, h, w) for (agentview, wrist), from the cache if present.
    With `blur`, of the frames blurred first (`frames.blurred`, up to `blur` px, one seed per camera)."""
    def frames(ds, view: int) -> np.ndarray:
        pixels = load_video_frames(ds, IMAGE_KEY.format(CAMERAS[view]))
        return pixels if blur is None else blurred(pixels, blur, seed=view)

    def make() -> list[torch.Tensor]:
        ds = open_dataset(root, required=[IMAGE_KEY.format(c) for c in CAMERAS], check_videos=False)
        latents = torch.stack([vision.encode_uint8(frames(ds, v)) for v in range(len(CAMERAS))], 1)
        return [latents[s].clone() for s in episode_slices(ds)]

    tag = "" if blur is None else f"_blur{blur:g}"
    return _cached(cache_dir / f"features_{dataset_identity(root)}_{vision_hash}{tag}.pt", make)


def gripper_tracks(root: Path, cache_dir: Path) -> list[torch.Tensor]:
    """Per episode, the agentview gripper's centroid in every frame (T, 2, NaN where the grounder sees none), from
    the dataset's real frames; cached by dataset identity (V plays no part)."""
    def make() -> list[torch.Tensor]:
        ds = open_dataset(root, required=[IMAGE_KEY.format(CAMERAS[0])], check_videos=False)
        centroids = torch.from_numpy(gripper_centroids(load_video_frames(ds, IMAGE_KEY.format(CAMERAS[0]))))
        return [centroids[s].clone() for s in episode_slices(ds)]

    return _cached(cache_dir / f"gripper_{dataset_identity(root)}.pt", make)


def episode_tracks(root: Path, cache_dir: Path, hand: bool) -> list[torch.Tensor]:
    """Per episode, its track in every frame (`track.track_dims`): the gripper's centroid (`gripper_tracks`), with
    `hand` followed by the recorded hand state (`observation.state`, as `track.with_hand` appends it)."""
    centroids = gripper_tracks(root, cache_dir)
    if not hand:
        return centroids
    states, _ = state_action_columns(root)
    return [with_hand(c, st) for c, st in zip(centroids, states, strict=True)]


def suite_sections(rows: list[dict], states: list[np.ndarray], actions: list[np.ndarray]) -> list[dict[str, str]]:
    """The grounded annotator's sections of suite episodes without an annotate stage (play)."""
    annotator = GroundedAnnotator()
    return [annotator.annotate(ALL_TASKS[row["task_name"]], int(row["seed"]), state, action)
            for row, state, action in zip(rows, states, actions, strict=True)]


def state_action_columns(root: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    ds = open_dataset(root, check_videos=False)
    states, actions = numeric_column(ds, "observation.state"), numeric_column(ds, "action")
    slices = episode_slices(ds)
    return [states[s] for s in slices], [actions[s] for s in slices]


def latent_episodes(latents: list[torch.Tensor], prompts: list[str], indices: list[int] | None = None,
                    grounding: dict[int, torch.Tensor] | None = None, gripper: list[torch.Tensor] | None = None,
                    motion: dict[int, torch.Tensor] | None = None):
    """LatentEpisodes for `indices` (default all); `grounding` maps an episode index to its first-frame maps,
    `gripper` lists every episode's gripper centroids (`gripper_tracks`), `motion` maps an episode index to its
    described motion (`annotate.motion`)."""
    idx = range(len(latents)) if indices is None else indices
    return [LatentEpisode(latents[i], prompts[i], None if grounding is None else grounding[i],
                          None if gripper is None else gripper[i], None if motion is None else motion[i])
            for i in idx]


def suite_episodes(root: Path, rows: list[dict], vision: FrozenVision, vision_hash: str, cache_dir: Path,
                   grounded: bool, indices: list[int] | None = None, tracked: bool = False,
                   hand: bool = False, motion: bool = False) -> list[LatentEpisode]:
    """A suite's (play's) episodes `indices` (default all) for the video model: V features, prompts from grounded
    sections, with `grounded` each episode's first-frame maps of its task's declared sub-goals (as fine-tuning
    builds them from an instruction), with `tracked` its track (`episode_tracks`, the hand's states too with
    `hand`), with `motion` the motion those sections state (`annotate.motion`)."""
    latents = encoded_dataset(root, vision, vision_hash, cache_dir)
    idx = list(range(len(latents))) if indices is None else list(indices)
    states, actions = state_action_columns(root)
    sections = dict(zip(idx, suite_sections([rows[i] for i in idx], [states[i] for i in idx],
                                            [actions[i] for i in idx]), strict=True))
    prompts = {i: conditioning_prompt(rows[i]["instruction"], sections[i]) for i in idx}
    maps = None
    if grounded:
        grid = latents[0].shape[-1]
        firsts = first_frames(root, idx)
        maps = {i: goal_maps(firsts[i], ALL_TASKS[rows[i]["task_name"]].subgoals, grid) for i in idx}
    tracks = episode_tracks(root, cache_dir, hand) if tracked else None
    return [LatentEpisode(latents[i], prompts[i], None if maps is None else maps[i],
                          None if tracks is None else tracks[i], motion_features(sections[i]) if motion else None)
            for i in idx]


def first_frames(root: Path, episodes: list[int]) -> dict[int, dict[str, np.ndarray]]:
    """Each listed episode's first RGB frame per camera (decoded from the dataset's videos, not from V)."""
    ds = open_dataset(root, required=[IMAGE_KEY.format(c) for c in CAMERAS], check_videos=False)
    slices = episode_slices(ds)
    frames = {c: load_video_frames(ds, IMAGE_KEY.format(c)) for c in CAMERAS}
    return {e: {c: frames[c][slices[e].start] for c in CAMERAS} for e in episodes}


def first_states(root: Path, episodes: list[int]) -> dict[int, np.ndarray]:
    """Each listed episode's recorded state (`observation.state`) in its first frame, where a hand track starts."""
    states, _ = state_action_columns(root)
    return {e: states[e][0] for e in episodes}


def demo_episodes(root: Path, rows: list[dict], regime: list[int], vision: FrozenVision, vision_hash: str,
                  cache_dir: Path, grounded: bool, tracked: bool, hand: bool = False,
                  motion: bool = False) -> list[LatentEpisode]:
    """The regime's demos (annotated `rows`) for the video model, in `regime`'s order: V features, the training
    prompt, with `grounded` the instruction's grounding maps of the first frame, with `tracked` the track
    (`episode_tracks`, the hand's states too with `hand`), with `motion` the motion their sections state."""
    latents = encoded_dataset(root, vision, vision_hash, cache_dir)
    prompts = [training_prompt(rows[i]) for i in range(len(latents))]
    maps = None
    if grounded:
        firsts = first_frames(root, regime)
        maps = {i: instruction_maps(firsts[i], rows[i]["task"], SCENES[TARGET_TASKS[rows[i]["task_name"]].scene],
                                    latents[0].shape[-1]) for i in regime}
    return latent_episodes(latents, prompts, regime, maps, episode_tracks(root, cache_dir, hand) if tracked else None,
                           {i: motion_features(rows[i]["sections"]) for i in regime} if motion else None)


def scene_episodes(rows: list[dict], scenes: set[str]) -> list[int]:
    """The indices of a suite's episodes (its `rows`) whose task is in one of `scenes`."""
    return [r["episode_index"] for r in rows if ALL_TASKS[r["task_name"]].scene in scenes]
