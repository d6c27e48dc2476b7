"""Recording import time per recorded minute: synthetic MCAP recordings of growing length, read and aligned.

    python bench/import_speed.py [--minutes 2.5 5 10 20] [--camera-hz 30] [--joint-hz 500] [--write-minutes 1]
                                 [--out FILE.json]

Each recording has the default topics: two 64x64 JPEG cameras at --camera-hz, joint states at --joint-hz
(stamped off the camera clock, so every frame needs a real search), actions at the camera rate and one task.
`recording_to_episode` (read through rosbags, align, decode what the frames use) is timed per length; time per
recorded minute staying flat as the length grows is the linear-time claim. `reference_align_s` times the
previous alignment (an array rebuilt from the stream's list for every camera frame) on the same times, for
the lengths up to --reference-max-minutes. The full import with the LeRobot dataset write (video encoding)
is timed once on a --write-minutes recording.
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from dreamfoca.data.lerobot_io import STATE_NAMES
from dreamfoca.data.mcap_io import CAMERA_TOPIC, import_recordings, msgdef, recording_to_episode, stamp
from dreamfoca.data.rosbag_io import read_streams
from dreamfoca.sim.env import CAMERAS

NS = 1_000_000_000


def write_recording(path: Path, minutes: float, camera_hz: int, joint_hz: int) -> dict[str, int]:
    """A synthetic recording; returns its message counts per topic kind."""
    from mcap_ros2.writer import Writer

    n_frames, n_joints = round(minutes * 60 * camera_hz), round(minutes * 60 * joint_hz)
    rng = np.random.default_rng(0)
    jpegs = []
    for k in range(16):  # a few distinct frames, reused: generation cost stays small next to the import
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) // 4 + 16 * k).save(buf, format="JPEG")
        jpegs.append(buf.getvalue())
    with open(path, "wb") as f:
        w = Writer(f)
        s = {n: w.register_msgdef(n, msgdef(n)) for n in ("sensor_msgs/msg/CompressedImage",
                                                          "sensor_msgs/msg/JointState",
                                                          "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String")}
        w.write_message("/task", s["std_msgs/msg/String"], {"data": "put the red cube on the plate"}, log_time=0)
        cam_t = [round(i * NS / camera_hz) + 1_000_000 for i in range(n_frames)]  # 1 ms after the joints start
        joint_t = [round(j * NS / joint_hz) + 137 for j in range(n_joints)]
        ci = ji = 0
        while ci < n_frames or ji < n_joints:  # interleaved in log-time order, as a recorder writes them
            if ji < n_joints and (ci >= n_frames or joint_t[ji] <= cam_t[ci]):
                ns = joint_t[ji]
                w.write_message("/joint_states", s["sensor_msgs/msg/JointState"], {
                    "header": {"stamp": stamp(ns)}, "name": STATE_NAMES, "position": [0.01 * ji, 0.0, 0.1, 0.04],
                    "velocity": [], "effort": []}, log_time=ns, publish_time=ns)
                ji += 1
                continue
            ns = cam_t[ci]
            for cam in CAMERAS:
                w.write_message(CAMERA_TOPIC.format(cam), s["sensor_msgs/msg/CompressedImage"], {
                    "header": {"stamp": stamp(ns), "frame_id": cam}, "format": "jpeg", "data": jpegs[ci % 16]},
                    log_time=ns, publish_time=ns)
            w.write_message("/action", s["std_msgs/msg/Float64MultiArray"], {
                "layout": {"dim": [], "data_offset": 0}, "data": [0.1, 0.0, 0.0, 1.0]}, log_time=ns, publish_time=ns)
            ci += 1
        w.finish()
    return {"camera_frames": n_frames, "joint_messages": n_joints}


def reference_align(clock: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The previous alignment: a fresh array from the stream's Python list for every camera frame."""
    as_list = times.tolist()
    return np.array([int(np.searchsorted(np.asarray(as_list, dtype=np.int64), t, side="right")) - 1
                     for t in clock.tolist()])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, nargs="+", default=[2.5, 5.0, 10.0, 20.0])
    ap.add_argument("--camera-hz", type=int, default=30)
    ap.add_argument("--joint-hz", type=int, default=500)
    ap.add_argument("--write-minutes", type=float, default=1.0)
    ap.add_argument("--reference-max-minutes", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in args.minutes:
            path = Path(tmp) / f"rec_{minutes}.mcap"
            counts = write_recording(path, minutes, args.camera_hz, args.joint_hz)
            t0 = time.perf_counter()
            ep, _ = recording_to_episode(path)
            seconds = time.perf_counter() - t0
            assert len(ep) == counts["camera_frames"], (len(ep), counts)
            row = {"minutes": minutes, **counts, "episode_s": round(seconds, 2),
                   "s_per_recorded_minute": round(seconds / minutes, 3), "mb": round(path.stat().st_size / 2**20, 1)}
            if minutes <= args.reference_max_minutes:
                rec = read_streams(path, ["/joint_states", CAMERA_TOPIC.format(CAMERAS[0])])
                clock, joints = rec.streams[CAMERA_TOPIC.format(CAMERAS[0])].times, rec.streams["/joint_states"]
                t0 = time.perf_counter()
                new = joints.latest_at(clock)
                row["align_s"] = round(time.perf_counter() - t0, 4)
                t0 = time.perf_counter()
                old = reference_align(clock, joints.times)
                row["reference_align_s"] = round(time.perf_counter() - t0, 2)
                assert np.array_equal(new, old)
            rows.append(row)
            print(json.dumps(row), flush=True)
            path.unlink()
        path = Path(tmp) / "write.mcap"
        counts = write_recording(path, args.write_minutes, args.camera_hz, args.joint_hz)
        t0 = time.perf_counter()
        n = import_recordings([path], Path(tmp) / "ds")
        full = {"minutes": args.write_minutes, **counts, "episodes": n,
                "import_with_dataset_write_s": round(time.perf_counter() - t0, 2)}
        print(json.dumps(full), flush=True)
    result = {"camera_hz": args.camera_hz, "joint_hz": args.joint_hz, "rows": rows, "full_import": full}
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
