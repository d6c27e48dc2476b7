"""Pseudo-labelling action-free videos with the IDM: a sliding window with overlap averaging.

Synthetic videos are keyframes every `stride` control steps. Windows start at every keyframe j (control step
c = j·stride), pair (c, c+H) — both keyframes, so H must be a multiple of the stride — and predict a_c..a_{c+H-1}.
Each control step's label is the mean over the windows that cover it; windows are processed in start order
with a noise stream seeded per video, so labels are deterministic. With `labels="state"` the hand's
actions are instead the displacement between consecutive keyframes of the hand position its state reader
reads, spread over the control steps between them and divided by what one unit of action moves the hand
(`MAX_DELTA` times the simulator's measured follow gain): the labelled path then stays within the reader's
error of the video's path, where summed chunk labels drift by their accumulated error. The gripper command
comes from the chunks either way; `labels="grasp"` is the state path with the first close after an open
moved to the lowest hand height read within the IDM's horizon after it (`close_at_bottom`): the chunks
label the close while the hand is still descending, and a hand that closes there grasps above the cube.
With `plan` (`planned_labels`) the hand's path is instead the one the video was made from (a world model's planned
hand path, the oracle expert's recorded one), the gripper `state`'s.
`labelled_videos` replays each video's labels in the simulator (`dreamfoca.eval.replay`); `pseudo_episodes` turns
the kept ones into training episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dreamfoca.artifacts import Synthetic
from dreamfoca.data.frames import load_video_frames
from dreamfoca.data.lerobot_io import IMAGE_KEY, ROI_KEY, numeric_column, open_dataset
from dreamfoca.data.recording import Episode
from dreamfoca.errors import UserFacingError
from dreamfoca.eval.replay import Replay, ReplayJob, replay
from dreamfoca.idm import LABELS, PLAN
from dreamfoca.idm.model import InverseDynamics
from dreamfoca.sim.env import CAMERAS, MAX_DELTA
from dreamfoca.vision.encoder import FrozenVision
from dreamfoca.worldmodel.data import encoded_dataset


class LabellingError(UserFacingError, ValueError):
    pass


def video_seed(train_seed: int, video: int) -> int:
    """The labelling noise seed of video `video` under a training seed: distinct per video and per seed."""
    return train_seed * 100_003 + video


@torch.no_grad()
def label_video(model: InverseDynamics, keyframes: torch.Tensor, stride: int, labels: str, seed: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """keyframes (K, views, C, h, w) -> (actions (T, 4), states (T, 4)) at control rate, T = (K−1)·stride + 1.

    The last control step repeats the previous action (nothing follows it); states are the IDM's estimate for
    each keyframe, held over the control steps until the next one. `labels` (`chunk` | `state` | `grasp`, igm.labels)
    says where the hand's actions come from and when the gripper closes (module doc).
    """
    h = model.cfg.horizon
    if h % stride:
        raise LabellingError(f"the IDM's frame offset H={h} is not a multiple of the video stride {stride}: "
                             f"its frame pairs would fall between keyframes; train the IDM with idm.horizon "
                             f"a multiple of worldmodel.stride")
    if labels not in LABELS:
        raise LabellingError(f"unknown labels {labels!r}: use one of {', '.join(LABELS)}")
    k = len(keyframes)
    total = (k - 1) * stride + 1
    sums = torch.zeros(total, model.cfg.action_dim)
    counts = torch.zeros(total)
    starts = np.arange(k)
    ends = np.minimum(starts + h // stride, k - 1)
    pairs = torch.stack([keyframes[starts], keyframes[ends]], dim=1)
    gen = torch.Generator().manual_seed(seed)
    chunks = model.predict(pairs, generator=gen)            # (K, H, A), in window-start order
    states = model.predict_state(pairs)                       # (K, 4)
    for j in range(k):
        c = j * stride
        n = min(h, total - 1 - c)
        if n <= 0:
            continue
        sums[c:c + n] += chunks[j, :n]
        counts[c:c + n] += 1
    actions = sums / counts.clamp_min(1)[:, None]
    if labels in ("state", "grasp") and k > 1:
        actions[:total - 1, :3] = path_actions(states[:, :3], stride, float(model.follow_gain))
    if total > 1:
        actions[-1] = actions[-2]
    held_states = states[np.minimum(np.arange(total) // stride, k - 1)].numpy().astype(np.float32)
    actions = actions.numpy().astype(np.float32)
    if labels == "grasp":
        close_at_bottom(actions, held_states[:, 2], window=h)
    return actions, held_states


def path_actions(path: torch.Tensor, stride: int, follow_gain: float) -> torch.Tensor:
    """(K, 3) hand positions (m) at consecutive keyframes -> ((K − 1) · stride, 3) hand actions that move the
    simulated hand along them: each displacement spread over the control steps between its keyframes and divided
    by what one unit of action moves the hand (`MAX_DELTA` · the measured follow gain), clamped to [−1, 1]."""
    per_step = (path[1:] - path[:-1]) / (stride * MAX_DELTA * follow_gain)
    return per_step.repeat_interleave(stride, dim=0).clamp(-1.0, 1.0)


def planned_labels(model: InverseDynamics, keyframes: torch.Tensor, planned: np.ndarray, stride: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A video's labels with its hand path taken from the one it was made from instead of read from its frames
    (`igm.labels=plan`): (actions (T, 4), states (T, 4)) at control rate, T = (K − 1) · stride + 1, as
    `label_video`. keyframes (K, views, C, h, w) the video, planned (K, 4) the hand's states at those keyframes: the
    plan a world model's track regressor drew it from (`synthesize`'s `hand_path`), or the path the oracle's expert
    took. The gripper is the IDM's `state` labelling of the video, so replayed beside that labelling the two differ
    only in where the hand goes: what the video's drawing (and the IDM's reading of it) loses of an executable
    plan. The states are the plan's, each held over the control steps until the next keyframe."""
    if len(planned) != len(keyframes):
        raise LabellingError(f"a plan of {len(planned)} keyframes for a video of {len(keyframes)}: plan the video's "
                             f"own length")
    actions, _ = label_video(model, keyframes, stride, "state", seed)
    if len(planned) > 1:
        actions[:-1, :3] = path_actions(torch.from_numpy(planned[:, :3]), stride, float(model.follow_gain)).numpy()
        actions[-1] = actions[-2]
    held = np.minimum(np.arange(len(actions)) // stride, len(planned) - 1)
    return actions, np.asarray(planned, dtype=np.float32)[held]


def close_at_bottom(actions: np.ndarray, height: np.ndarray, window: int) -> None:
    """Delay, in place, the first close command (gripper > 0) after an open one (<= 0) in `actions` (T, 4) to
    the control step of the lowest `height` (T,) among it and the `window` steps after it; the steps in
    between repeat the open command before it. A video that never opens, or never closes after opening,
    is left as it is."""
    grip = actions[:, 3]
    opened = np.flatnonzero(grip <= 0)
    if not len(opened):
        return
    closes = opened[0] + np.flatnonzero(grip[opened[0]:] > 0)
    if not len(closes):
        return
    first = int(closes[0])
    bottom = first + int(np.argmin(height[first:first + window + 1]))
    actions[first:bottom, 3] = actions[first - 1, 3]


def episode_replay_jobs(model: InverseDynamics, episodes: list[Episode], latents: list[torch.Tensor], stride: int,
                        labels: str, seed: int, keyframes: int | None = None) -> list[ReplayJob]:
    """Expert episodes as action-free videos, relabelled: each episode's V latents (T, views, C, h, w) at
    control rate kept every `stride` steps (the first `keyframes` + 1 keyframes, or all), labelled as `igm` labels a
    video (`idm_labeller`; for labels `plan` the hand path is the episode's recorded one), as a replay of the
    episode's initial state and instruction."""
    cut = slice(None, None if keyframes is None else keyframes + 1)
    paths = {k: ep.state[::stride][cut] for k, ep in enumerate(episodes)} if labels == PLAN else None
    label = idm_labeller(model, stride, labels, seed, paths)
    return [ReplayJob(ep.task_name, ep.seed, ep.instruction, label(k, lat[::stride][cut])[0])
            for k, (ep, lat) in enumerate(zip(episodes, latents, strict=True))]


def label_error(model: InverseDynamics, episodes: list[tuple[torch.Tensor, np.ndarray]], stride: int, labels: str,
                seed: int = 0) -> dict[str, float]:
    """The labelling pipeline on perfect videos: each episode's true frames kept every `stride` control steps
    (an oracle video), labelled by `label_video`, against the actions the expert took. episodes: (latents
    (T, views, C, h, w) at control rate, actions (T, 4)). Mean |â − a| and the predicted/true hand-speed ratio."""
    err, grip, pred_speed, true_speed = [], [], 0.0, 0.0
    for k, (lat, actions) in enumerate(episodes):
        pseudo, _ = label_video(model, lat[::stride], stride, labels, seed=seed + k)
        n = min(len(pseudo) - 1, len(actions))  # the last label repeats its neighbour: nothing follows it
        if n <= 0:
            continue
        diff = np.abs(pseudo[:n] - actions[:n])
        err.append(diff[:, :3].mean(1))
        grip.append(diff[:, 3])
        pred_speed += float(np.linalg.norm(pseudo[:n, :3], axis=1).sum())
        true_speed += float(np.linalg.norm(actions[:n, :3], axis=1).sum())
    return {"mae_xyz": float(np.concatenate(err).mean()), "mae_gripper": float(np.concatenate(grip).mean()),
            "magnitude_ratio_xyz": pred_speed / max(true_speed, 1e-8), "stride": stride}


Video = tuple[int, torch.Tensor, dict[str, np.ndarray], dict[str, np.ndarray]]  # index, latents, frames, boxes


def dataset_videos(root: Path, vision: FrozenVision, vision_hash: str, cache: Path, episodes: list[int] | None,
                   step: int) -> Iterator[Video]:
    """Per episode (index, V latents, frames, boxes) of every `step`-th row: a synthetic set as written (step 1),
    real demo videos at the synthetic videos' keyframe stride."""
    ds = open_dataset(root, required=[IMAGE_KEY.format(cam) for cam in CAMERAS], check_videos=False)
    latents = encoded_dataset(root, vision, vision_hash, cache)
    frames = {cam: load_video_frames(ds, IMAGE_KEY.format(cam)) for cam in CAMERAS}
    rois = {cam: numeric_column(ds, ROI_KEY.format(cam)) for cam in CAMERAS}
    bounds = [(int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in ds.meta.episodes]
    picked = list(range(len(bounds))) if episodes is None else list(episodes)
    for k in picked:
        lo, hi = bounds[k]
        rows = np.arange(lo, hi, step)
        yield (k, latents[k][::step], {cam: frames[cam][rows] for cam in CAMERAS},
               {cam: rois[cam][rows] for cam in CAMERAS})


@dataclass(frozen=True)
class LabelledVideo:
    """What became of one labelled video: its instruction, what the open-loop replay of its labels did, the
    labels' mean hand speed |a_xyz| and whether it went into the pseudo-labelled set."""

    index: int
    instruction: str
    replay: Replay
    speed: float
    kept: bool

    @property
    def achieved(self) -> bool:
        """Whether the replay of its labels achieved its instruction."""
        return self.replay.achieved


def labelled_videos(videos: Iterable[Video], rows: dict[int, dict],
                    label: Callable[[int, torch.Tensor], tuple[np.ndarray, np.ndarray]], replay_filter: bool
                    ) -> Iterator[tuple[LabelledVideo, Video, np.ndarray, np.ndarray]]:
    """Label each video (`label(index, keyframes) -> (actions, states)` at control rate) and replay its labels
    open loop from its source demo's initial state (row: source_task, demo_seed, instruction): yield
    (what became of it, the video, actions, states), `kept` meaning its replay achieved its instruction or
    there is no `replay_filter`."""
    for video in videos:
        k, lat = video[0], video[1]
        actions, states = label(k, lat)
        r = rows[k]
        done = replay(ReplayJob(r["source_task"], r["demo_seed"], r["instruction"], actions))
        speed = float(np.linalg.norm(actions[:, :3], axis=1).mean())
        kept = done.achieved or not replay_filter
        yield LabelledVideo(k, r["instruction"], done, speed, kept), video, actions, states


def pseudo_episodes(videos: Iterable[Video], rows: dict[int, dict], stride: int,
                    label: Callable[[int, torch.Tensor], tuple[np.ndarray, np.ndarray]], replay_filter: bool,
                    log: list[LabelledVideo]) -> Iterator[Episode]:
    """The kept `labelled_videos` as training episodes (row also: seed), each keyframe held over `stride` control
    steps: every video, or with `replay_filter` only those whose replay achieves their instruction. Every video,
    kept or not, is appended to `log`."""
    for done, (k, lat, frames, roi), actions, states in labelled_videos(videos, rows, label, replay_filter):
        log.append(done)
        if not done.kept:
            continue
        r = rows[k]
        hold = np.minimum(np.arange(len(actions)) // stride, len(lat) - 1)
        yield Episode(task_name=r["source_task"], instruction=r["instruction"], seed=r["seed"], success=True,
                      images={cam: frames[cam][hold] for cam in CAMERAS}, state=states, action=actions,
                      roi={cam: roi[cam][hold] for cam in CAMERAS}, meta={"source_episode": k})


def idm_labeller(model: InverseDynamics, stride: int, labels: str, train_seed: int,
                 hand_paths: dict[int, np.ndarray] | None = None
                 ) -> Callable[[int, torch.Tensor], tuple[np.ndarray, np.ndarray]]:
    """`label(index, keyframes) -> (actions, states)` for `pseudo_episodes`, as `igm` labels its videos: with each
    video's own noise seed (`video_seed`), `label_video`, or for labels `plan` `planned_labels` with the video's
    entry of `hand_paths` (index -> (K, 4), the hand path each video was made from)."""
    if labels == PLAN and hand_paths is None:
        raise LabellingError("labels 'plan' need the hand path each video was made from")

    def label(k: int, keyframes: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        if labels == PLAN:
            return planned_labels(model, keyframes, hand_paths[k], stride, seed=video_seed(train_seed, k))
        return label_video(model, keyframes, stride, labels, seed=video_seed(train_seed, k))
    return label


def synthetic_labeller(model: InverseDynamics, stride: int, labels: str, train_seed: int, syn: Synthetic
                       ) -> Callable[[int, torch.Tensor], tuple[np.ndarray, np.ndarray]]:
    """`idm_labeller` for the kept videos of a synthesize stage: with labels `plan`, the hand path each was made
    from (`Synthetic.hand_paths`, a clear error where the videos carry none)."""
    return idm_labeller(model, stride, labels, train_seed, syn.hand_paths() if labels == PLAN else None)


def replay_log(videos: Iterable[Video], rows: dict[int, dict],
               label: Callable[[int, torch.Tensor], tuple[np.ndarray, np.ndarray]]) -> list[LabelledVideo]:
    """What the open-loop replay of each video's labels did (`labelled_videos`), writing nothing; `kept` marks
    the videos whose replay achieved their instruction."""
    return [done for done, *_ in labelled_videos(videos, rows, label, True)]
