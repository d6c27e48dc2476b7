"""Decode all frames of a LeRobot dataset's videos at once, in dataset order, for training.

Random access through `LeRobotDataset.__getitem__` decodes per frame; training the encoder and the video
model wants every frame, so each mp4 is decoded once sequentially and sliced by the episode metadata.
"""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
from PIL import Image, ImageFilter

from dreamfoca.data.lerobot_io import DatasetError


def _decode_file(path: Path) -> np.ndarray:
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def load_video_frames(ds, key: str) -> np.ndarray:
    """(N, H, W, 3) uint8 for every dataset frame of video feature `key`, aligned with `ds.hf_dataset`."""
    if key not in ds.meta.video_keys:
        raise DatasetError(f"dataset {ds.root} has no video feature {key!r}; it has {ds.meta.video_keys}")
    files: dict[tuple[int, int], np.ndarray] = {}
    out = []
    fps = ds.fps
    for ep in ds.meta.episodes:
        chunk, index = int(ep[f"videos/{key}/chunk_index"]), int(ep[f"videos/{key}/file_index"])
        if (chunk, index) not in files:
            rel = ds.meta.video_path.format(video_key=key, chunk_index=chunk, file_index=index)
            files[(chunk, index)] = _decode_file(Path(ds.root) / rel)
        frames = files[(chunk, index)]
        start = int(round(float(ep[f"videos/{key}/from_timestamp"]) * fps))
        length = int(ep["dataset_to_index"]) - int(ep["dataset_from_index"])
        if start + length > len(frames):
            raise DatasetError(f"video {key} of episode {ep['episode_index']} in {ds.root} is shorter than its "
                               f"metadata says ({len(frames)} frames, needs {start + length}); rebuild the dataset")
        out.append(frames[start:start + length])
    return np.concatenate(out)


def episode_slices(ds) -> list[slice]:
    return [slice(int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in ds.meta.episodes]


def pretrain_heldout(n_episodes: int) -> tuple[list[int], list[int]]:
    """(train, held-out) episode indices of the play suite: every tenth episode is held out from both V and the
    base video model, for their metrics."""
    val = [i for i in range(n_episodes) if i % 10 == 9] or [n_episodes - 1]
    return [i for i in range(n_episodes) if i not in val] or val, val


def gaussian_blur(frame: np.ndarray, sigma: float) -> np.ndarray:
    """One (H, W, 3) uint8 frame blurred by a Gaussian of standard deviation `sigma` pixels."""
    return np.asarray(Image.fromarray(frame).filter(ImageFilter.GaussianBlur(float(sigma))))


def blurred(frames: np.ndarray, max_sigma: float, seed: int) -> np.ndarray:
    """(N, H, W, 3) uint8 frames, each Gaussian-blurred with its own standard deviation drawn uniformly from
    [0, `max_sigma`] pixels (seeded, so the same frames blur alike every time): sharp real frames made to look
    like a video model's, whose fine detail (the fingers, a cube's edges) is smeared."""
    sigmas = np.random.default_rng(seed).uniform(0.0, max_sigma, len(frames))
    if not len(frames):
        return frames.copy()
    return np.stack([gaussian_blur(f, s) for f, s in zip(frames, sigmas, strict=True)])
