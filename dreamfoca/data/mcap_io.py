"""MCAP (ROS 2 profile) export and import of LeRobot episodes, so recordings open in Foxglove / Rerun / ros2 tools.

One file per episode, zstd-compressed, CDR messages with `ros2msg` schemas written here:

- `/camera/<cam>/image_raw/compressed`  sensor_msgs/msg/CompressedImage, format "jpeg", one per frame
- `/joint_states`                       sensor_msgs/msg/JointState (name = state names, position = observation.state)
- `/action`                             std_msgs/msg/Float64MultiArray, one per frame (if the dataset has actions)
- `/task`                               std_msgs/msg/String, published once at the episode start (the instruction
                                        holds for the whole episode; a latched-style single message keeps it cheap)
- metadata record `episode`             index, task, fps, seed, success (strings; seed/success from the
                                        `episodes.jsonl` sidecar next to the dataset dir, empty if unknown)

Frame t is stamped `start_ns + t / fps` seconds in integer nanoseconds, and log_time == publish_time == header
stamp. Import reads one episode per recording (an MCAP file, a rosbag2 folder or .db3, a ROS 1 bag; through
`rosbags`, see `rosbag_io`), takes the camera (agentview) messages as the frame clock and gives each frame the
latest message of every other topic logged at or before that camera message (by log time, which every
recorded message has, unlike header stamps). Import never deletes what it did not create.

CLI:
    python -m dreamfoca.data.mcap_io export --dataset ROOT --episode N --out FILE.mcap
    python -m dreamfoca.data.mcap_io import --out ROOT FILE [FILE2 ...] [--topic-map JSON] [--overwrite]
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from dreamfoca.atomic import atomic_path
from dreamfoca.data.lerobot_io import (
    ACTION_NAMES,
    IMAGE_KEY,
    STATE_NAMES,
    DatasetError,
    check_dataset_target,
    open_dataset,
    write_dataset,
)
from dreamfoca.data.recording import Episode
from dreamfoca.data.rosbag_io import RECORDING_KINDS, Stream, check_recording, read_streams
from dreamfoca.sim.env import CAMERAS

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
CAMERA_TOPIC = "/camera/{}/image_raw/compressed"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
TASK_KEY = "task"
DEFAULT_TOPIC_MAP: dict[str, str] = {
    **{CAMERA_TOPIC.format(c): IMAGE_KEY.format(c) for c in CAMERAS},
    "/joint_states": STATE_KEY,
    "/action": ACTION_KEY,
    "/task": TASK_KEY,
}
IMPORT_KEYS = (*[IMAGE_KEY.format(c) for c in CAMERAS], STATE_KEY, ACTION_KEY, TASK_KEY)
REQUIRED_KEYS = (*[IMAGE_KEY.format(c) for c in CAMERAS], STATE_KEY)
CLOCK_KEY = IMAGE_KEY.format(CAMERAS[0])  # frames follow this camera's messages

# ---------------------------------------------------------------------------------------------------------------
# ROS 2 message definitions (ros2msg text). Each entry: body and the types it refers to; a full schema is the
# body followed by every dependency, each after a line of '=' and a `MSG: pkg/Type` line.
# ---------------------------------------------------------------------------------------------------------------

_MSG_BODIES: dict[str, tuple[str, tuple[str, ...]]] = {
    "builtin_interfaces/Time": ("int32 sec\nuint32 nanosec", ()),
    "std_msgs/Header": ("builtin_interfaces/Time stamp\nstring frame_id", ("builtin_interfaces/Time",)),
    "std_msgs/String": ("string data", ()),
    "std_msgs/MultiArrayDimension": ("string label\nuint32 size\nuint32 stride", ()),
    "std_msgs/MultiArrayLayout": ("std_msgs/MultiArrayDimension[] dim\nuint32 data_offset",
                                  ("std_msgs/MultiArrayDimension",)),
    "std_msgs/Float64MultiArray": ("std_msgs/MultiArrayLayout layout\nfloat64[] data", ("std_msgs/MultiArrayLayout",)),
    "sensor_msgs/CompressedImage": ("std_msgs/Header header\nstring format\nuint8[] data", ("std_msgs/Header",)),
    "sensor_msgs/Image": ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                          "uint8 is_bigendian\nuint32 step\nuint8[] data", ("std_msgs/Header",)),
    "sensor_msgs/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                               "float64[] effort", ("std_msgs/Header",)),
}


def _short(datatype: str) -> str:
    """'sensor_msgs/msg/JointState' -> 'sensor_msgs/JointState' (the form used inside .msg text)."""
    parts = datatype.split("/")
    return f"{parts[0]}/{parts[-1]}"


def msgdef(datatype: str) -> str:
    """Full ros2msg schema text for `datatype` (e.g. 'sensor_msgs/msg/JointState'), dependencies appended."""
    name = _short(datatype)
    if name not in _MSG_BODIES:
        raise KeyError(f"no message definition for {datatype!r}; known: {sorted(_MSG_BODIES)}")
    order: list[str] = []

    def visit(n: str) -> None:
        for dep in _MSG_BODIES[n][1]:
            if dep not in order:  # in order of first reference, as ROS 2 tools write them
                order.append(dep)
                visit(dep)

    visit(name)
    parts = [_MSG_BODIES[name][0]]
    for dep in order:
        parts.append("=" * 80 + f"\nMSG: {dep}\n" + _MSG_BODIES[dep][0])
    return "\n".join(parts) + "\n"


def stamp(ns: int) -> dict[str, int]:
    """builtin_interfaces/Time from integer nanoseconds."""
    return {"sec": ns // NS_PER_S, "nanosec": ns % NS_PER_S}


def frame_time_ns(t: int, fps: float, start_ns: int = 0) -> int:
    """Integer-nanosecond time of frame t (t / fps seconds after `start_ns`)."""
    return start_ns + round(t * NS_PER_S / fps)


# ---------------------------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------------------------


def _to_hwc_uint8(x: Any) -> np.ndarray:
    """LeRobot gives images as CHW float in [0, 1]; tools want HWC uint8."""
    arr = x.numpy() if hasattr(x, "numpy") else np.asarray(x)
    if arr.ndim == 3 and arr.shape[0] in (1, 3) and arr.shape[-1] not in (1, 3):
        arr = arr.transpose(1, 2, 0)
    if arr.dtype != np.uint8:
        arr = (arr * 255).round().clip(0, 255).astype(np.uint8)
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return arr


def encode_jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _feature_names(feat: dict, n: int, prefix: str) -> list[str]:
    """Flat names for a vector feature; LeRobot allows a list, a {group: list} dict, or nothing."""
    names = feat.get("names")
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    if isinstance(names, list) and len(names) == n and all(isinstance(s, str) for s in names):
        return list(names)
    return [f"{prefix}_{i}" for i in range(n)]


def _sidecar_row(dataset_root: Path, episode_index: int) -> dict:
    """The `episodes.jsonl` row for an episode (written next to the dataset by the demos/play stages), or {}."""
    path = dataset_root.parent / "episodes.jsonl"
    if not path.exists():
        return {}
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            if row.get("episode_index") == episode_index:
                return row
    return {}


def export_episode(dataset_root: Path | str, episode_index: int, out_path: Path | str, jpeg_quality: int = 90,
                   start_ns: int = 0) -> Path:
    """Write one dataset episode as an MCAP file (ROS 2 profile, zstd), atomically; returns `out_path`.

    Any `observation.images.<cam>` feature becomes a camera topic, so datasets with other cameras export too.
    Videos are not pre-checked (that decodes the whole dataset); a broken file fails while reading the frames.
    """
    from mcap_ros2.writer import Writer

    dataset_root, out_path = Path(dataset_root), Path(out_path)
    ds = open_dataset(dataset_root, check_videos=False)
    n_eps = ds.meta.total_episodes
    if not 0 <= episode_index < n_eps:
        raise DatasetError(f"dataset {dataset_root} has episodes 0..{n_eps - 1}; "
                           f"episode {episode_index} does not exist")
    feats = ds.meta.features
    fps = ds.meta.fps
    cams = [k.split(".", 2)[2] for k, f in feats.items()
            if k.startswith("observation.images.") and f["dtype"] in ("video", "image")]
    has_state, has_action = STATE_KEY in feats, ACTION_KEY in feats
    state_names = _feature_names(feats[STATE_KEY], feats[STATE_KEY]["shape"][0], "joint") if has_state else []
    ep_meta = ds.meta.episodes[episode_index]
    start, end = int(ep_meta["dataset_from_index"]), int(ep_meta["dataset_to_index"])
    row = _sidecar_row(dataset_root, episode_index)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_path) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        schemas = {name: writer.register_msgdef(name, msgdef(name)) for name in (
            "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray",
            "std_msgs/msg/String")}
        task = ""
        for t, i in enumerate(range(start, end)):
            item = ds[i]
            ns = frame_time_ns(t, fps, start_ns)
            if t == 0:
                task = str(item.get("task", ""))
                writer.write_message("/task", schemas["std_msgs/msg/String"], {"data": task},
                                     log_time=ns, publish_time=ns, sequence=0)
            for cam in cams:
                img = _to_hwc_uint8(item[IMAGE_KEY.format(cam)])
                msg = {"header": {"stamp": stamp(ns), "frame_id": cam}, "format": "jpeg",
                       "data": encode_jpeg(img, jpeg_quality)}
                writer.write_message(CAMERA_TOPIC.format(cam), schemas["sensor_msgs/msg/CompressedImage"], msg,
                                     log_time=ns, publish_time=ns, sequence=t)
            if has_state:
                msg = {"header": {"stamp": stamp(ns), "frame_id": ""}, "name": state_names,
                       "position": [float(v) for v in item[STATE_KEY].tolist()], "velocity": [], "effort": []}
                writer.write_message("/joint_states", schemas["sensor_msgs/msg/JointState"], msg,
                                     log_time=ns, publish_time=ns, sequence=t)
            if has_action:
                values = [float(v) for v in item[ACTION_KEY].tolist()]
                msg = {"layout": {"dim": [{"label": "action", "size": len(values), "stride": len(values)}],
                                  "data_offset": 0}, "data": values}
                writer.write_message("/action", schemas["std_msgs/msg/Float64MultiArray"], msg,
                                     log_time=ns, publish_time=ns, sequence=t)
        writer.add_metadata("episode", {
            "index": str(episode_index), "task": task, "fps": str(fps),
            "seed": "" if row.get("seed") is None else str(row["seed"]),
            "success": "" if row.get("success") is None else str(row["success"]),
            "task_name": str(row.get("task_name", "")), "length": str(end - start),
            "dataset": dataset_root.name,
        })
        writer.finish()
    return out_path


# ---------------------------------------------------------------------------------------------------------------
# Import
# ---------------------------------------------------------------------------------------------------------------


def resolve_topic_map(topic_map: dict[str, str] | None) -> dict[str, str]:
    """User entries (topic -> key) win; keys they leave unmapped keep the default topic."""
    user = dict(topic_map or {})
    bad = {t: k for t, k in user.items() if k not in IMPORT_KEYS}
    if bad:
        raise DatasetError(f"topic map targets unknown keys {bad}; valid keys are {list(IMPORT_KEYS)}")
    keys = list(user.values())
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise DatasetError(f"topic map sends several topics to {dup}; map exactly one topic to each key")
    merged = dict(user)
    for topic, key in DEFAULT_TOPIC_MAP.items():
        if key not in keys and topic not in merged:
            merged[topic] = key
    return merged


def decode_image(msg: Any) -> np.ndarray:
    """HWC uint8 RGB from a CompressedImage (any format PIL reads) or a raw sensor_msgs/Image."""
    data = bytes(msg.data)
    if hasattr(msg, "format"):
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
    enc = msg.encoding.lower()
    if enc not in channels:
        raise DatasetError(f"raw image encoding {msg.encoding!r} is not supported; use one of {sorted(channels)}")
    c, h, w = channels[enc], msg.height, msg.width
    step = msg.step or w * c
    arr = np.frombuffer(data, np.uint8)[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)
    if enc.startswith("bgr"):
        arr = arr[..., [2, 1, 0]]
    elif c == 4:
        arr = arr[..., :3]
    elif c == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return np.ascontiguousarray(arr)


def _vector(msg: Any, topic: str, key: str, names: list[str]) -> np.ndarray:
    """4 floats from a JointState (reordered by joint name when the names match) or a *MultiArray."""
    if hasattr(msg, "position"):
        values, msg_names = list(msg.position), list(msg.name or [])
        if set(names) <= set(msg_names) and len(msg_names) == len(values):
            values = [values[msg_names.index(n)] for n in names]
    elif hasattr(msg, "data"):
        values = list(msg.data)
    else:
        raise DatasetError(f"topic {topic} (for {key}) carries {type(msg).__name__} messages; expected "
                           f"sensor_msgs/msg/JointState or std_msgs/msg/Float*MultiArray")
    if len(values) != len(names):
        raise DatasetError(f"topic {topic} gives {len(values)} values per message but {key} has {len(names)} "
                           f"({names})")
    return np.asarray(values, dtype=np.float32)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    if img.shape[:2] == (size, size):
        return img
    return np.asarray(Image.fromarray(img).resize((size, size), Image.Resampling.BILINEAR))


def _read_recording(path: Path, topic_map: dict[str, str], user_keys: set[str]) -> tuple[dict[str, Stream], dict]:
    """Streams of the mapped topics keyed by dataset key (raw, in log-time order) and the `episode` metadata."""
    rec = read_streams(path, list(topic_map))
    by_key = {k: t for t, k in topic_map.items()}
    for key in IMPORT_KEYS:
        topic = by_key.get(key)
        if topic is None or topic in rec.topics:
            continue
        if key in REQUIRED_KEYS or key in user_keys:
            raise DatasetError(f"{path}: topic {topic!r} (for {key}) is not in the recording; it has {rec.topics}. "
                               f"Pass a topic map, e.g. --topic-map '{{\"/your/topic\": \"{key}\"}}'")
    streams = {topic_map[t]: s for t, s in rec.streams.items()}
    for key in REQUIRED_KEYS:
        if key not in streams:
            raise DatasetError(f"{path}: topic {by_key[key]!r} (for {key}) has no messages")
    return streams, rec.metadata.get("episode", {})


def _estimate_fps(times: np.ndarray) -> int:
    if len(times) < 2:
        raise DatasetError("cannot infer fps from a single camera frame; pass fps")
    return max(1, round(NS_PER_S / float(np.median(np.diff(times)))))


def recording_to_episode(path: Path | str, topic_map: dict[str, str] | None = None, image_size: int | None = None,
                         default_task: str = "unspecified task") -> tuple[Episode, int | None]:
    """One recording (MCAP, rosbag2 folder or .db3, ROS 1 bag) as an Episode (no ROI) aligned on the camera
    clock; also returns the fps its metadata states.

    Each camera frame gets the latest message of every other topic logged at or before it. Leading camera
    frames logged before the first message of another required topic are dropped (a recording usually starts
    its streams a little apart); the task is the first /task message, else the metadata's.
    """
    path = Path(path)
    user_keys = set((topic_map or {}).values())
    streams, meta = _read_recording(path, resolve_topic_map(topic_map), user_keys)
    clock = streams[CLOCK_KEY]
    others = {k: s for k, s in streams.items() if k not in (CLOCK_KEY, TASK_KEY)}
    picks = {k: s.latest_at(clock.times) for k, s in others.items()}
    keep = np.ones(len(clock.times), bool)
    for idx in picks.values():
        keep &= idx >= 0
    frames = np.flatnonzero(keep)
    if not len(frames):
        raise DatasetError(f"{path}: no {clock.topic} frame has a message of every other topic at or before it "
                           f"({ {k: s.topic for k, s in others.items()} })")
    if len(frames) < len(clock.times):
        log.warning("%s: dropped %d leading frames logged before every topic had a message", path,
                    len(clock.times) - len(frames))
    index = {CLOCK_KEY: frames} | {k: idx[frames] for k, idx in picks.items()}

    size = image_size
    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    for c in CAMERAS:
        key = IMAGE_KEY.format(c)
        for i in index[key]:
            img = decode_image(streams[key].message(int(i)))
            if size is None:
                if img.shape[0] != img.shape[1]:
                    raise DatasetError(f"{path}: {streams[key].topic} images are {img.shape[1]}x{img.shape[0]}; "
                                       f"the dataset stores square images, pass image_size to resize")
                size = img.shape[0]
            images[c].append(_resize(img, size))

    def vectors(key: str, names: list[str]) -> np.ndarray:
        s = streams[key]
        return np.stack([_vector(s.message(int(i)), s.topic, key, names) for i in index[key]])

    state = vectors(STATE_KEY, STATE_NAMES)
    action = vectors(ACTION_KEY, ACTION_NAMES) if ACTION_KEY in streams else None
    task = str(streams[TASK_KEY].message(0).data) if TASK_KEY in streams else meta.get("task") or default_task
    seed = meta.get("seed", "")
    ep = Episode(task_name=meta.get("task_name") or path.stem, instruction=task,
                 seed=int(seed) if seed.lstrip("-").isdigit() else -1, success=meta.get("success") == "True",
                 images={c: np.stack(v) for c, v in images.items()}, state=state, action=action, roi={},
                 meta={"source": str(path), "camera_times_ns": clock.times[frames].tolist()})
    fps = None
    if meta.get("fps"):
        fps = round(float(meta["fps"]))
    elif len(clock.times) > 1:
        fps = _estimate_fps(clock.times)
    return ep, fps


def import_recordings(paths: Iterable[Path | str] | Path | str, out_root: Path | str,
                      topic_map: dict[str, str] | None = None, fps: int | None = None, image_size: int | None = None,
                      default_task: str = "unspecified task", repo_id: str = "dreamfoca/imported",
                      overwrite: bool = False) -> int:
    """Write recordings (one episode each, in the given order) as a LeRobot dataset; returns the count.

    `topic_map` maps topic -> dataset key and overrides the defaults only for the keys it names. The cameras and
    the state are required; actions are optional (if absent in every file, the dataset has no `action`) unless the
    map names an action topic. fps: argument, else the first file's `episode` metadata, else the camera rate.
    Images are resized (not cropped) to `image_size` if given, else all follow the first file's square size.
    An existing non-empty `out_root` is refused unless `overwrite`, and then only a LeRobot dataset is replaced;
    every input file is checked before the first one is read.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise DatasetError("no recordings given")
    out_root = Path(out_root)
    check_dataset_target(out_root, overwrite)
    for p in paths:
        check_recording(p)
    first, first_fps = recording_to_episode(paths[0], topic_map, image_size, default_task)
    size = int(first.images[CAMERAS[0]].shape[1])
    rate = fps or first_fps
    if rate is None:
        raise DatasetError(f"{paths[0]}: cannot tell the frame rate (no metadata, one frame); pass fps")
    with_action = first.action is not None

    def episodes() -> Iterator[Episode]:
        yield first
        for p in paths[1:]:
            ep, ep_fps = recording_to_episode(p, topic_map, size, default_task)
            if (ep.action is not None) != with_action:
                raise DatasetError(f"{p} {'lacks' if with_action else 'has'} an action topic but {paths[0]} "
                                   f"{'has' if with_action else 'lacks'} one; all files must carry the same topics")
            if fps is None and ep_fps is not None and ep_fps != rate:
                log.warning("%s runs at %s fps but the dataset uses %s (from %s)", p, ep_fps, rate, paths[0])
            yield ep

    return write_dataset(episodes(), out_root, size, repo_id=repo_id, fps=int(rate), with_action=with_action,
                         with_roi=False, overwrite=overwrite, total=len(paths), desc="import")


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def _parse_topic_map(text: str | None) -> dict[str, str] | None:
    """A JSON object given inline or as a path to a .json file."""
    if not text:
        return None
    if not text.lstrip().startswith("{") and Path(text).exists():
        text = Path(text).read_text()
    try:
        mapping = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"--topic-map is not valid JSON ({e}); give e.g. '{{\"/cam\": \"{CLOCK_KEY}\"}}'") from e
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise DatasetError("--topic-map must be a JSON object of topic -> dataset key strings")
    return mapping


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dreamfoca.data.mcap_io", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="one dataset episode -> one MCAP file")
    ex.add_argument("--dataset", required=True, type=Path, help="LeRobot dataset root")
    ex.add_argument("--episode", required=True, type=int)
    ex.add_argument("--out", required=True, type=Path)
    ex.add_argument("--jpeg-quality", type=int, default=90)
    ex.add_argument("--start-ns", type=int, default=0, help="timestamp of frame 0, integer ns")
    im = sub.add_parser("import", help="recordings (one episode each) -> a LeRobot dataset",
                        description=f"Each FILE is {RECORDING_KINDS}.")
    im.add_argument("--out", required=True, type=Path, help="dataset root to write (new or empty)")
    im.add_argument("--overwrite", action="store_true", help="replace the LeRobot dataset at --out (nothing else)")
    im.add_argument("files", nargs="+", type=Path)
    im.add_argument("--topic-map", default=None, help="JSON object topic -> key (inline or a file path)")
    im.add_argument("--fps", type=int, default=None)
    im.add_argument("--image-size", type=int, default=None)
    im.add_argument("--task", default="unspecified task", help="instruction when a file has neither /task nor metadata")
    args = parser.parse_args(argv)
    try:
        if args.cmd == "export":
            out = export_episode(args.dataset, args.episode, args.out, args.jpeg_quality, args.start_ns)
            print(f"wrote {out}")
        else:
            n = import_recordings(args.files, args.out, _parse_topic_map(args.topic_map), args.fps, args.image_size,
                                  default_task=args.task, overwrite=args.overwrite)
            print(f"wrote {n} episodes to {args.out}")
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
