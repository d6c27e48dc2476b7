"""Writing a LeRobot dataset: our rolling video files (`lerobot_io.VIDEO_FILE_MB`) against LeRobot's default file
size, on the same recorded episodes, in one run.

LeRobot appends each saved episode's video to its camera's current mp4 by remuxing the whole file, so one file
for every episode makes a dataset's writing time grow with the square of its episode count. The bench writes the
first `--episodes` episodes of a stage's `episode_cache/` both ways, reports seconds per episode for each tenth of
the run, and checks that both datasets decode to the same frames and hold the same table.

    python bench/dataset_write_speed.py --cache /work/quick_outputs/play/d4a9779af2be/episode_cache \\
        --episodes 400 --out docs/results/dataset_write_speed.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _bench  # noqa: F401  (puts the checkout on sys.path, offline)
import numpy as np

from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import load_video_frames
from dreamfoca.data.lerobot_io import IMAGE_KEY, VIDEO_FILE_MB, open_dataset, write_dataset
from dreamfoca.data.recording import Episode
from dreamfoca.sim.env import CAMERAS


def timed_write(paths: list[Path], root: Path, image_size: int, file_mb: int) -> tuple[float, list[float]]:
    """Write the episodes with video files rolling over at `file_mb`; (total seconds, seconds per episode)."""
    stamps = [time.perf_counter()]

    def episodes():
        for p in paths:
            yield Episode.load(p)
            stamps.append(time.perf_counter())  # the previous episode is saved when the next one is asked for

    write_dataset(episodes(), root, image_size, repo_id="bench/write", desc=f"{file_mb} MB files",
                  video_file_mb=file_mb)
    stamps.append(time.perf_counter())
    return stamps[-1] - stamps[0], list(np.diff(stamps[1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="a stage's episode_cache/ (one folder per task)")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--default-mb", type=int, default=200, help="LeRobot's DEFAULT_VIDEO_FILE_SIZE_IN_MB")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    paths = sorted(args.cache.rglob("*.npz"))[:args.episodes]
    image_size = Episode.load(paths[0]).images[CAMERAS[0]].shape[1]
    result: dict = {"episodes": len(paths), "image_size": image_size, "cache": args.cache.name, "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        timed_write(paths[:3], Path(tmp) / "warm-up", image_size, VIDEO_FILE_MB)  # imports, encoder start-up
        roots = {}
        for label, mb in (("rolling", VIDEO_FILE_MB), ("lerobot_default", args.default_mb)):
            roots[label] = Path(tmp) / label
            total, per_episode = timed_write(paths, roots[label], image_size, mb)
            tenths = [float(np.mean(chunk)) for chunk in np.array_split(per_episode, 10)]
            ds = open_dataset(roots[label])
            files = len({(int(e[f"videos/{IMAGE_KEY.format(CAMERAS[0])}/chunk_index"]),
                          int(e[f"videos/{IMAGE_KEY.format(CAMERAS[0])}/file_index"])) for e in ds.meta.episodes})
            result["runs"][label] = {"video_file_mb": mb, "seconds": round(total, 1),
                                     "seconds_per_episode_by_tenth": [round(t, 3) for t in tenths],
                                     "video_files_per_camera": files}
            print(label, result["runs"][label])
        a, b = open_dataset(roots["rolling"]), open_dataset(roots["lerobot_default"])
        same_frames = all(np.array_equal(load_video_frames(a, IMAGE_KEY.format(c)),
                                         load_video_frames(b, IMAGE_KEY.format(c))) for c in CAMERAS)
        table_a, table_b = a.hf_dataset.with_format("numpy")[:], b.hf_dataset.with_format("numpy")[:]
        same_table = table_a.keys() == table_b.keys() and all(np.array_equal(table_a[k], table_b[k]) for k in table_a)
    result["same_decoded_frames"] = bool(same_frames)
    result["same_table"] = bool(same_table)
    runs = result["runs"]
    result["speedup"] = round(runs["lerobot_default"]["seconds"] / runs["rolling"]["seconds"], 2)
    write_json_atomic(args.out, result)
    print({k: result[k] for k in ("same_decoded_frames", "same_table", "speedup")})


if __name__ == "__main__":
    main()
