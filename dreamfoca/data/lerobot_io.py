"""Datasets as LeRobot v3 (`lerobot.datasets.LeRobotDataset`): the feature schema, writing, opening.

A dataset is built in `<root>.partial` and renamed to `<root>` only after `finalize()`, so a reader
never sees a half-written dataset and a rerun after a crash starts the build cleanly. Writing never deletes
what it did not create: an existing non-empty root is refused unless `overwrite` is set, and even then only a
LeRobot dataset is replaced; a `.partial` left by a crashed build is removed only when it is one.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dreamfoca.data.recording import Episode
from dreamfoca.errors import UserFacingError
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# SVT-AV1 (LeRobot's video encoder, in-process through PyAV) prints ~10 info lines per encoded video; keep its
# errors only. A user who wants the encoder's log sets SVT_LOG (0 fatal .. 4 debug) before starting.
os.environ.setdefault("SVT_LOG", "1")

# LeRobot appends each saved episode's video to its camera's current mp4 by remuxing the whole file, so a file
# that holds every episode makes writing quadratic in the episode count. Files roll over at this size instead
# (stream copy: the decoded frames are the same either way).
VIDEO_FILE_MB = 1

IMAGE_KEY = "observation.images.{}"
ROI_KEY = "observation.roi.{}"
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "finger_gap"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]


class DatasetError(UserFacingError, ValueError):
    """A dataset on disk that cannot be used; the message names the problem and the fix."""


def features(image_size: int, with_action: bool = True, with_roi: bool = True, with_state: bool = True) -> dict:
    feats: dict = {}
    for cam in CAMERAS:
        feats[IMAGE_KEY.format(cam)] = {"dtype": "video", "shape": (image_size, image_size, 3),
                                        "names": ["height", "width", "channels"]}
    if with_state:  # synthetic videos have neither proprioception nor actions
        feats["observation.state"] = {"dtype": "float32", "shape": (4,), "names": STATE_NAMES}
    if with_action:
        feats["action"] = {"dtype": "float32", "shape": (4,), "names": ACTION_NAMES}
    if with_roi:
        for cam in CAMERAS:
            feats[ROI_KEY.format(cam)] = {"dtype": "float32", "shape": (4,), "names": ["x0", "y0", "x1", "y1"]}
    return feats


def is_lerobot_dataset(root: Path) -> bool:
    """A LeRobot dataset root (finished or a build in progress): it holds `meta/info.json`."""
    return (root / "meta" / "info.json").is_file()


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and next(path.iterdir(), None) is None


def check_dataset_target(root: Path, overwrite: bool = False) -> None:
    """Raise DatasetError unless `write_dataset(root)` may write there without destroying anything it did not make.

    Called before any input is read, so a refused target costs nothing.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} is a file, not a folder; choose another output folder for the dataset")
    if root.exists() and not _is_empty_dir(root):
        if not overwrite:
            raise DatasetError(f"{root} already exists and is not empty; choose a new output folder, or pass "
                               f"--overwrite to replace the LeRobot dataset there")
        if not is_lerobot_dataset(root):
            raise DatasetError(f"{root} is not a LeRobot dataset (no meta/info.json), so it is not replaced even "
                               f"with --overwrite; choose another output folder")
    partial = _partial(root)
    if partial.exists() and not (_is_empty_dir(partial) or is_lerobot_dataset(partial)):
        raise DatasetError(f"{partial} exists and is not a dataset build left by dreamfoca; move it away or choose "
                           f"another output folder")


def _partial(root: Path) -> Path:
    return root.with_name(root.name + ".partial")


def write_dataset(episodes: Iterable[Episode], root: Path, image_size: int, repo_id: str = "dreamfoca/demos",
                  fps: int = CONTROL_HZ, with_action: bool | None = None, with_roi: bool | None = None,
                  with_state: bool | None = None, overwrite: bool = False, total: int | None = None,
                  desc: str = "write dataset", video_file_mb: float = VIDEO_FILE_MB) -> int:
    """Write episodes (in order) as a LeRobot dataset at `root`, atomically. Returns the episode count.

    `with_action` / `with_roi` default to what the first episode carries: a recording imported from elsewhere
    (MCAP) has no interaction boxes (`roi` empty) and may have no actions (`action` None). `overwrite` lets a
    finished LeRobot dataset at `root` be replaced (stages rebuilding their own output pass it); the old one is
    removed only after the new one is in place. A build that raises removes its `.partial`. A console bar
    counts the episodes written (`total` of them, when the caller knows), each encoded as it is saved. Each
    camera's video files roll over at `video_file_mb`.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    check_dataset_target(root, overwrite)
    it = iter(episodes)
    first = next(it, None)
    if with_action is None:
        with_action = first is None or first.action is not None
    if with_roi is None:
        with_roi = first is None or bool(first.roi)
    if with_state is None:
        with_state = first is None or first.state is not None
    partial = _partial(root)
    if partial.exists():
        shutil.rmtree(partial)  # checked above: empty, or a LeRobot build a crashed run left
    feats = features(image_size, with_action, with_roi, with_state)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=feats, root=partial,
                               robot_type="dreamfoca_tabletop", use_videos=True)
    ds.meta.update_chunk_settings(video_files_size_in_mb=video_file_mb)
    try:
        with _quiet_datasets(), quiet_ffmpeg():
            episodes_ = itertools.chain([] if first is None else [first], it)
            count = _write_episodes(ds, tqdm(episodes_, total=total, desc=desc, unit="ep"), with_action, with_roi,
                                    with_state)
    except BaseException:
        with contextlib.suppress(Exception):
            ds.finalize()  # closes LeRobot's parquet writers, which would otherwise write into the removed folder
        shutil.rmtree(partial, ignore_errors=True)
        raise
    images_dir = partial / "images"
    if images_dir.exists():
        shutil.rmtree(images_dir)  # temporary PNGs LeRobot leaves behind after encoding
    if root.exists():
        # swap, then drop the old dataset: at every instant one complete dataset sits at `root` or beside it
        old = root.with_name(f".{root.name}.old{os.getpid()}")
        os.replace(root, old)
        os.replace(partial, root)
        shutil.rmtree(old)
    else:
        os.replace(partial, root)
    return count


@contextlib.contextmanager
def quiet_ffmpeg() -> Iterator[None]:
    """FFmpeg's errors only while encoding: its encoders and muxers log statistics and passes at info level
    (libx264 ~10 lines per file, the mp4 muxer's faststart pass). FFmpeg's own level is set too, because LeRobot
    restores FFmpeg's printing callback after every video it encodes."""
    import av.logging

    before = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)
    try:
        yield
    finally:
        av.logging.set_level(before)
        av.logging.set_libav_level(av.logging.INFO)  # FFmpeg's default


@contextlib.contextmanager
def _quiet_datasets() -> Iterator[None]:
    """Hide the Hugging Face `datasets` bars LeRobot triggers per episode ("Map: 100%"); ours counts episodes."""
    from datasets.utils import logging as ds_logging

    was = ds_logging.is_progress_bar_enabled()
    ds_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was:
            ds_logging.enable_progress_bar()


def _write_episodes(ds, episodes: Iterable[Episode], with_action: bool, with_roi: bool, with_state: bool) -> int:
    """Add every episode's frames to an open LeRobotDataset and finalize it; returns the episode count."""
    count = 0
    for ep in episodes:
        lacks = [k for k, miss in (("action", with_action and ep.action is None), ("roi", with_roi and not ep.roi))
                 if miss]
        if lacks:
            raise DatasetError(f"episode {count} ({ep.task_name}) lacks {lacks} but the dataset is being written "
                               f"with them; give every episode the same fields")
        for t in range(len(ep)):
            frame = {IMAGE_KEY.format(c): ep.images[c][t] for c in CAMERAS}
            if with_roi:
                frame.update({ROI_KEY.format(c): ep.roi[c][t] for c in CAMERAS})
            if with_state:
                frame["observation.state"] = ep.state[t]
            if with_action:
                frame["action"] = ep.action[t]
            frame["task"] = ep.instruction
            ds.add_frame(frame)
        ds.save_episode()
        count += 1
    ds.finalize()
    return count


def default_video_backend() -> str:
    """torchcodec when its FFmpeg libraries load (2-4x faster), else LeRobot's pyav backend."""
    try:
        import torchcodec.decoders  # noqa: F401  (raises when system FFmpeg is missing)
    except Exception:  # noqa: BLE001 - any load failure means: use pyav
        return "pyav"
    return "torchcodec"


def open_dataset(root: Path | str, required: Iterable[str] = (), delta_timestamps: dict | None = None,
                 video_backend: str | None = None, check_videos: bool = True):
    """Open a LeRobot dataset from a local root with clear errors for the usual ways it can be broken."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not root.exists():
        raise DatasetError(f"dataset path {root} does not exist; run `python runner.py stage=demos` "
                           f"or pass the root of a LeRobot dataset")
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise DatasetError(f"{root} is not a LeRobot v3 dataset (no meta/info.json); point at the dataset root")
    info = json.loads(info_path.read_text())
    missing = [k for k in required if k not in info["features"]]
    if missing:
        raise DatasetError(f"dataset {root} lacks features {missing}; it has {sorted(info['features'])}. "
                           f"Map your keys to the dreamfoca names (see DESIGN.md, data contract)")
    if check_videos:
        check_video_files(root, info)
    logging.getLogger("lerobot").setLevel(logging.WARNING)
    return LeRobotDataset(repo_id=f"local/{root.name}", root=root, delta_timestamps=delta_timestamps,
                          video_backend=video_backend or default_video_backend())


def numeric_column(ds, key: str) -> np.ndarray:
    """Feature `key` of every row of an opened dataset as float32 (N, ...), converted from its Arrow table in one
    batch. `np.asarray(ds.hf_dataset[key])` walks the column row by row through LeRobot's torch transform instead,
    about a hundred times slower on a play suite's rows (bench/dataset_read_speed.py)."""
    rows = ds.hf_dataset.with_format("numpy", columns=[key])[:]
    return np.asarray(rows[key], dtype=np.float32)


def check_video_files(root: Path, info: dict) -> None:
    """Decode every video file: a truncated or corrupt mp4 fails here, by name, not mid-training."""
    import av

    for key, feat in info["features"].items():
        if feat["dtype"] != "video":
            continue
        files = sorted((root / "videos" / key).rglob("*.mp4"))
        if not files:
            raise DatasetError(f"dataset {root} declares video {key!r} but has no mp4 files for it; "
                               f"rebuild it (python runner.py stage=demos force=true)")
        decoded = 0
        for f in files:
            try:
                with av.open(str(f)) as container:
                    decoded += sum(1 for _ in container.decode(video=0))
            except Exception as e:  # noqa: BLE001 - any decoder failure means the same thing to the user
                raise DatasetError(f"video file {f} is corrupt or unreadable ({type(e).__name__}: {e}); "
                                   f"delete the dataset and rebuild it "
                                   f"(python runner.py stage=demos force=true)") from e
        if decoded < info["total_frames"]:
            raise DatasetError(f"videos for {key!r} in {root} hold {decoded} frames but the dataset has "
                               f"{info['total_frames']}: a file is truncated; rebuild the dataset")
