"""Policy training data: V features of every frame (from the shared feature cache) plus state, actions and
interaction boxes, and the minibatch sampler (action chunks, FOCA future offsets).

Any LeRobot dataset with the data-contract keys works; which keys are required depends on the losses: the
flow-matching loss needs `action` and `observation.state`, the explicit loss needs `observation.roi.*`, the
implicit loss falls back to whole-image pooling without boxes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dreamfoca.data.frames import episode_slices
from dreamfoca.data.lerobot_io import IMAGE_KEY, ROI_KEY, DatasetError, numeric_column, open_dataset
from dreamfoca.policy.configuration import FocaConfig
from dreamfoca.policy.foca import future_indices, sample_future_offsets
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.vision.encoder import FrozenVision
from dreamfoca.worldmodel.data import encoded_dataset

log = logging.getLogger("dreamfoca.policy")


def instruction_ids(instructions: list[str]) -> np.ndarray:
    """Equal instruction <=> equal id (FOCA's negatives are rows of a different id)."""
    ids = {t: j for j, t in enumerate(sorted(set(instructions)))}
    return np.array([ids[t] for t in instructions], dtype=np.int64)


@dataclass
class PolicyData:
    grids: torch.Tensor               # (N, views, C, h, w) standardised V features, every frame
    state: torch.Tensor | None        # (N, 4)
    action: torch.Tensor | None       # (N, 4)
    roi: torch.Tensor | None          # (N, views, 4) boxes in [0, 1]; zeros = unknown / empty
    starts: np.ndarray                # (E,) first frame of each episode
    ends: np.ndarray                  # (E,) one past its last frame
    instructions: list[str]           # (E,)
    task_ids: np.ndarray              # (E,) equal ids <=> equal instruction
    row_steps: int = 1                # control steps between consecutive rows (synthetic videos: the stride)
    sample_stride: int = 1            # only every n-th row of an episode starts a sample (its own frame)

    @property
    def frames(self) -> int:
        return len(self.grids)

    @property
    def episodes(self) -> int:
        return len(self.starts)

    def sample(self, batch: int, rng: np.random.Generator, chunk: int, future: FocaConfig | None = None) -> Batch:
        return sample_batch(self, batch, rng, chunk, future)


def load_policy_data(root: Path, vision: FrozenVision, vision_hash: str, cache_dir: Path,
                     episodes: list[int] | None = None, need_actions: bool = True, need_roi: bool = False,
                     sample_stride: int = 1, blur: float | None = None) -> PolicyData:
    """Read a LeRobot dataset (optionally a subset of its episodes) into a PolicyData. The dataset's fps gives
    `row_steps`; `sample_stride` > 1 marks rows that hold a frame over several control steps (a pseudo-labelled
    video at control rate): samples then start only on the rows that carry their own frame. With `blur`, the
    features are of the frames blurred (`encoded_dataset`)."""
    required = [IMAGE_KEY.format(c) for c in CAMERAS]
    required += ["action", "observation.state"] if need_actions else []
    if need_roi:
        required += [ROI_KEY.format(c) for c in CAMERAS]
    try:
        ds = open_dataset(root, required=required, check_videos=False)
    except DatasetError as e:
        if need_roi and "observation.roi" in str(e):
            raise DatasetError(f"{e}. The explicit FOCA loss needs interaction boxes: record them "
                               f"(demos do) or run the grounder, or turn the loss off (losses without 'exp')"
                               ) from None
        raise
    latents = encoded_dataset(root, vision, vision_hash, cache_dir, blur)
    slices = episode_slices(ds)
    picked = list(range(len(slices))) if episodes is None else list(episodes)
    bad = [i for i in picked if not 0 <= i < len(slices)]
    if bad:
        raise DatasetError(f"episode indices {bad[:5]} are not in {root} ({len(slices)} episodes)")
    cols = ds.hf_dataset.column_names

    def column(key: str) -> torch.Tensor | None:
        if key not in cols:
            return None
        values = torch.from_numpy(numeric_column(ds, key))
        return torch.cat([values[slices[i]] for i in picked]) if picked else values[:0]

    roi = None
    if all(ROI_KEY.format(c) in cols for c in CAMERAS):
        roi = torch.stack([column(ROI_KEY.format(c)) for c in CAMERAS], dim=1)
    else:
        log.info("dataset %s has no interaction boxes: implicit targets pool the whole image", root)
    lengths = np.array([slices[i].stop - slices[i].start for i in picked], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    instructions = [ds.meta.episodes[i]["tasks"][0] for i in picked]
    return PolicyData(
        grids=torch.cat([latents[i] for i in picked]), state=column("observation.state"),
        action=column("action") if need_actions else None, roi=roi, starts=starts, ends=starts + lengths,
        instructions=instructions, task_ids=instruction_ids(instructions),
        row_steps=max(1, round(CONTROL_HZ / ds.fps)), sample_stride=sample_stride)


@dataclass
class Batch:
    grids: torch.Tensor                    # (B, views, C, h, w) at t
    texts: list[str]
    task_ids: torch.Tensor                 # (B,)
    state: torch.Tensor | None = None      # (B, 4)
    actions: torch.Tensor | None = None    # (B, H, 4)
    action_valid: torch.Tensor | None = None  # (B, H) False past the episode end
    future_grids: torch.Tensor | None = None  # (B, frames, views, C, h, w)
    future_boxes: torch.Tensor | None = None  # (B, frames, views, 4)


def sample_frames(data: PolicyData, batch: int, rng: np.random.Generator, need_future: bool = False
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(episode, global frame index) pairs, uniform over the rows that may start a sample: every
    `sample_stride`-th row of an episode, and (`need_future`) never its last row, so a future t+ > t exists."""
    lengths = data.ends - data.starts - (1 if need_future else 0)
    allowed = np.maximum(0, -(-lengths // data.sample_stride))
    if allowed.sum() == 0:
        raise DatasetError("no episode is long enough to sample from (a future frame needs two frames)")
    cum = np.cumsum(allowed)  # with stride 1 and no future this is `ends`: the draws are the plain uniform ones
    ep = np.searchsorted(cum, rng.integers(0, cum[-1], batch), side="right")
    t = data.starts[ep] + (rng.random(batch) * allowed[ep]).astype(np.int64) * data.sample_stride
    return ep, t


def sample_batch(data: PolicyData, batch: int, rng: np.random.Generator, chunk: int,
                 future: FocaConfig | None = None) -> Batch:
    """Uniform over frames; the action chunk a_t..a_{t+H-1} (masked past the end) and, for FOCA, futures."""
    ep, t = sample_frames(data, batch, rng, need_future=future is not None)
    out = Batch(grids=data.grids[t], texts=[data.instructions[e] for e in ep],
                task_ids=torch.from_numpy(data.task_ids[ep]))
    if data.action is not None:
        idx = t[:, None] + np.arange(chunk)[None]
        valid = idx < data.ends[ep][:, None]
        idx = np.minimum(idx, data.ends[ep][:, None] - 1)
        out.actions = data.action[idx]
        out.action_valid = torch.from_numpy(valid)
        out.state = data.state[t]
    if future is not None:
        # k counts control steps whatever the dataset's frame rate; in rows that is k / row_steps, at least 1
        k = sample_future_offsets(rng, batch, future.gamma, future.k_max)
        rows = np.maximum(1, np.rint(k / data.row_steps).astype(np.int64))
        fidx = future_indices(t, rows, data.ends[ep] - 1, future.future_frames)
        out.future_grids = data.grids[fidx]
        out.future_boxes = data.roi[fidx] if data.roi is not None else torch.zeros(batch, future.future_frames,
                                                                                    data.grids.shape[1], 4)
    return out


def _cat_field(objs: list, name: str) -> torch.Tensor | None:
    """Concatenate one tensor field across objects; None when any of them lacks it."""
    values = [getattr(o, name) for o in objs]
    return None if any(v is None for v in values) else torch.cat(values)


def concat_data(parts: list[PolicyData]) -> PolicyData:
    """One PolicyData from several (e.g. play + demos for the IDM); instructions keep one id space."""
    if len({(p.row_steps, p.sample_stride) for p in parts}) > 1:
        raise DatasetError("datasets at different frame rates or sample strides cannot be concatenated; "
                           "mix them with Mixture instead")
    offsets = np.cumsum([0] + [p.frames for p in parts[:-1]])
    instructions = [t for p in parts for t in p.instructions]
    shifted = list(zip(parts, offsets, strict=True))
    return PolicyData(grids=_cat_field(parts, "grids"), state=_cat_field(parts, "state"),
                      action=_cat_field(parts, "action"), roi=_cat_field(parts, "roi"),
                      starts=np.concatenate([p.starts + o for p, o in shifted]),
                      ends=np.concatenate([p.ends + o for p, o in shifted]),
                      instructions=instructions, task_ids=instruction_ids(instructions),
                      row_steps=parts[0].row_steps, sample_stride=parts[0].sample_stride)


@dataclass
class Mixture:
    """Minibatches drawn from several datasets in fixed proportions (IGM: real demos + pseudo-labelled; FOCA
    co-training: real demos + action-free videos, whose rows get no action loss)."""

    parts: list[PolicyData]
    fractions: list[float]

    def __post_init__(self) -> None:
        tasks = {t for p in self.parts for t in p.instructions}
        self._ids = {t: j for j, t in enumerate(sorted(tasks))}  # one id space across the parts, built once

    def sample(self, batch: int, rng: np.random.Generator, chunk: int, future: FocaConfig | None = None) -> Batch:
        counts = np.floor(np.array(self.fractions) / sum(self.fractions) * batch).astype(int)
        counts[0] += batch - counts.sum()
        batches = [sample_batch(p, int(n), rng, chunk, future) for p, n in zip(self.parts, counts, strict=True) if n]
        if any(b.actions is not None for b in batches):
            for b in batches:  # action-free rows (videos) next to labelled ones: masked out of the action loss
                if b.actions is None:
                    n = len(b.texts)
                    b.actions, b.state = torch.zeros(n, chunk, 4), torch.zeros(n, 4)
                    b.action_valid = torch.zeros(n, chunk, dtype=torch.bool)
        texts = [t for b in batches for t in b.texts]
        fields = ("grids", "state", "actions", "action_valid", "future_grids", "future_boxes")
        return Batch(texts=texts, task_ids=torch.tensor([self._ids[t] for t in texts]),
                     **{f: _cat_field(batches, f) for f in fields})

    @property
    def frames(self) -> int:
        return sum(p.frames for p in self.parts)

    @property
    def episodes(self) -> int:
        return sum(p.episodes for p in self.parts)


def episodes_data(episodes: list, grids: list[torch.Tensor]) -> PolicyData:
    """Recorded episodes (`data.recording.Episode`, with actions) on their V features, one grid tensor each."""
    lengths = np.array([len(e) for e in episodes])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    names = [e.instruction for e in episodes]
    return PolicyData(grids=torch.cat(grids), state=torch.from_numpy(np.concatenate([e.state for e in episodes])),
                      action=torch.from_numpy(np.concatenate([e.action for e in episodes])), roi=None, starts=starts,
                      ends=starts + lengths, instructions=names, task_ids=instruction_ids(names))
