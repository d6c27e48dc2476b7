"""MCAP export/import: real simulator episodes, real LeRobot datasets, real MCAP files read back with ROS 2 decoding."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import SeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer
from PIL import Image

from dreamfoca.data.lerobot_io import ACTION_NAMES, IMAGE_KEY, ROI_KEY, STATE_NAMES, DatasetError, open_dataset
from dreamfoca.data.mcap_io import (
    CAMERA_TOPIC,
    export_episode,
    import_recordings,
    main,
    msgdef,
    resolve_topic_map,
    stamp,
)
from dreamfoca.sim.env import CAMERAS

NS = 1_000_000_000
START_NS = 1_700_000_000 * NS + 123_456_789  # a realistic wall-clock start; exercises the sec/nanosec split
SCHEMAS = {
    **{CAMERA_TOPIC.format(c): "sensor_msgs/msg/CompressedImage" for c in CAMERAS},
    "/joint_states": "sensor_msgs/msg/JointState",
    "/action": "std_msgs/msg/Float64MultiArray",
    "/task": "std_msgs/msg/String",
}


def _frames(ds, index: int) -> dict:
    """All frames of one dataset episode: images HWC uint8, vectors float32, plus the task string."""
    ep = ds.meta.episodes[index]
    items = [ds[i] for i in range(int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))]
    out = {k: np.stack([it[k].numpy() for it in items]) for k in items[0] if k != "task"}
    for k in list(out):
        if k.startswith("observation.images."):
            out[k] = (out[k].transpose(0, 2, 3, 1) * 255).round().clip(0, 255).astype(np.uint8)
    out["task"] = items[0]["task"]
    return out


def _read(path: Path) -> tuple[dict[str, list], dict[str, str], dict[str, dict]]:
    """topic -> [(schema name, message, decoded)], channel topic -> schema name, metadata name -> dict."""
    msgs: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append((schema.name, message, decoded))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return msgs, schemas, meta


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> dict:
    """Two recorded expert episodes written as a LeRobot dataset with the stages' `episodes.jsonl` sidecar."""
    from dreamfoca.data.lerobot_io import write_dataset
    from dreamfoca.data.recording import record_episode
    from dreamfoca.sim.env import TabletopEnv

    stage = tmp_path_factory.mktemp("stage")
    env = TabletopEnv("goal_push_blue_front", image_size=64)
    eps = [record_episode(env, seed=s) for s in (0, 1)]
    env.close()
    assert write_dataset(eps, stage / "dataset", 64) == 2
    rows = [{"episode_index": i, "task_name": e.task_name, "seed": e.seed, "success": e.success,
             "instruction": e.instruction, "length": len(e)} for i, e in enumerate(eps)]
    (stage / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    ds = open_dataset(stage / "dataset")
    assert {"action", *(ROI_KEY.format(c) for c in CAMERAS)} <= set(ds.meta.features)  # default write keeps them
    return {"root": stage / "dataset", "episodes": eps, "frames": [_frames(ds, i) for i in range(2)], "dir": stage}


@pytest.fixture(scope="module")
def exported(source) -> list[Path]:
    """Episode 0 through the CLI, episode 1 through the function with a wall-clock start offset."""
    out = source["dir"] / "mcap"
    p0 = out / "ep0.mcap"
    assert main(["export", "--dataset", str(source["root"]), "--episode", "0", "--out", str(p0)]) == 0
    p1 = export_episode(source["root"], 1, out / "ep1.mcap", start_ns=START_NS)
    assert sorted(p.name for p in out.iterdir()) == ["ep0.mcap", "ep1.mcap"]  # no temp files left behind
    return [p0, p1]


@pytest.mark.parametrize("index,start", [(0, 0), (1, START_NS)])
def test_export_topics_schemas_timestamps_and_metadata(source, exported, index, start):
    msgs, schemas, meta = _read(exported[index])
    n = len(source["frames"][index]["observation.state"])
    assert schemas == SCHEMAS
    for topic in SCHEMAS:
        assert all(s == SCHEMAS[topic] for s, _, _ in msgs[topic])
        assert len(msgs[topic]) == (1 if topic == "/task" else n), topic
        for t, (_, m, d) in enumerate(msgs[topic]):
            assert isinstance(m.log_time, int) and m.log_time == m.publish_time == start + t * NS // 10
            if hasattr(d, "header"):
                assert d.header.stamp.sec * NS + d.header.stamp.nanosec == m.log_time
    assert msgs["/task"][0][2].data == source["episodes"][index].instruction
    ep = meta["episode"]
    assert ep["index"] == str(index) and ep["task"] == source["episodes"][index].instruction
    assert ep["fps"] == "10" and ep["seed"] == str(index) and ep["success"] == str(source["episodes"][index].success)
    assert all(isinstance(v, str) for v in ep.values())
    with open(exported[index], "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
        assert chunks and all(c.compression == "zstd" for c in chunks)
        f.seek(0)
        n_msgs = sum(1 for _ in SeekingReader(f, validate_crcs=True).iter_messages())
        assert n_msgs == 4 * n + 1  # 2 cameras, joints, action per frame; one task


def test_export_values_match_the_dataset(source, exported):
    msgs, _, _ = _read(exported[0])
    ref = source["frames"][0]
    for cam in CAMERAS:
        for t, (_, _, d) in enumerate(msgs[CAMERA_TOPIC.format(cam)]):
            assert d.format == "jpeg" and d.header.frame_id == cam
            img = np.asarray(Image.open(io.BytesIO(bytes(d.data))).convert("RGB"))
            assert img.shape == (64, 64, 3)
            mae = np.abs(img.astype(int) - ref[IMAGE_KEY.format(cam)][t].astype(int)).mean()
            assert mae < 12, (cam, t, mae)
    joints = [d for _, _, d in msgs["/joint_states"]]
    assert all(list(d.name) == STATE_NAMES for d in joints)
    np.testing.assert_allclose([d.position for d in joints], ref["observation.state"], atol=1e-6)
    actions = [d for _, _, d in msgs["/action"]]
    np.testing.assert_allclose([d.data for d in actions], ref["action"], atol=1e-6)
    assert actions[0].layout.dim[0].size == len(ACTION_NAMES)


def test_round_trip_import_gives_the_same_episodes(source, exported, tmp_path):
    assert import_recordings(exported, tmp_path / "imported") == 2
    ds = open_dataset(tmp_path / "imported", required=["observation.state", "action"])
    assert ds.meta.fps == 10 and ds.meta.total_episodes == 2
    assert not any(k.startswith("observation.roi.") for k in ds.meta.features)  # imported recordings have no ROI
    for i in range(2):
        got, ref = _frames(ds, i), source["frames"][i]
        assert len(got["observation.state"]) == len(ref["observation.state"])
        np.testing.assert_allclose(got["observation.state"], ref["observation.state"], atol=1e-6)
        np.testing.assert_allclose(got["action"], ref["action"], atol=1e-6)
        for cam in CAMERAS:
            key = IMAGE_KEY.format(cam)
            assert got[key].shape == ref[key].shape
            assert np.abs(got[key].astype(int) - ref[key].astype(int)).mean() < 12
        assert got["task"] == source["episodes"][i].instruction


def _solid(value: int, size: int) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = value, 255 - value, 128
    return img


def test_custom_topic_map_aligns_on_the_camera_clock(tmp_path):
    """A hand-written recording with other topic names, a raw 80x80 camera, a PNG wrist camera, joint states at
    20 Hz in another joint order, no action topic and the task only in metadata; imported through the CLI."""
    path, t0 = tmp_path / "mine.mcap", 5 * NS
    with open(path, "wb") as f:
        w = Writer(f)
        raw, comp, js = (w.register_msgdef(n, msgdef(n)) for n in (
            "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/JointState"))
        for k in range(10):  # front camera (the frame clock) at 10 Hz from t0
            ns = t0 + k * NS // 10
            w.write_message("/front/image_raw", raw, {
                "header": {"stamp": stamp(ns), "frame_id": "front"}, "height": 80, "width": 80, "encoding": "rgb8",
                "is_bigendian": 0, "step": 240, "data": _solid(20 * k, 80).tobytes()}, log_time=ns)
        for k in range(10):  # wrist camera at 10 Hz, 30 ms after the front one
            ns, buf = t0 + k * NS // 10 + 30_000_000, io.BytesIO()
            Image.fromarray(_solid(200 - 20 * k, 64)).save(buf, format="PNG")
            w.write_message("/hand/compressed", comp, {"header": {"stamp": stamp(ns)}, "format": "png",
                                                       "data": buf.getvalue()}, log_time=ns)
        for j in range(20):  # joints at 20 Hz, starting 50 ms late: the first camera frame has none and is dropped
            ns = t0 + 50_000_000 + j * NS // 20
            w.write_message("/robot/joints", js, {"header": {"stamp": stamp(ns)}, "name": STATE_NAMES[::-1],
                                                  "position": [j + 3.0, j + 2.0, j + 1.0, float(j)]}, log_time=ns)
        w.add_metadata("episode", {"task": "stack the mugs"})
        w.finish()
    topic_map = {"/front/image_raw": IMAGE_KEY.format("agentview"), "/hand/compressed": IMAGE_KEY.format("wrist"),
                 "/robot/joints": "observation.state"}
    out = tmp_path / "ds"
    assert main(["import", "--out", str(out), str(path), "--topic-map", json.dumps(topic_map),
                 "--image-size", "64"]) == 0
    ds = open_dataset(out)
    assert ds.meta.fps == 10 and "action" not in ds.meta.features and ROI_KEY.format("wrist") not in ds.meta.features
    got = _frames(ds, 0)
    assert len(got["observation.state"]) == 9 and got["task"] == "stack the mugs"
    for i, k in enumerate(range(1, 10)):  # front frame k at t0 + 100k ms
        j = 2 * k - 1  # latest joints at or before it: t0 + 50 + 50 j ms = t0 + 100 k ms exactly
        np.testing.assert_allclose(got["observation.state"][i], [j, j + 1, j + 2, j + 3])
        front, wrist = got[IMAGE_KEY.format("agentview")][i], got[IMAGE_KEY.format("wrist")][i]
        assert abs(front[..., 0].astype(int).mean() - 20 * k) < 6
        assert abs(wrist[..., 0].astype(int).mean() - (200 - 20 * (k - 1))) < 6  # wrist k-1 (30 ms earlier)


def test_missing_camera_topic_is_a_clear_error(tmp_path):
    path = tmp_path / "nocam.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        comp, js = (w.register_msgdef(n, msgdef(n)) for n in ("sensor_msgs/msg/CompressedImage",
                                                               "sensor_msgs/msg/JointState"))
        buf = io.BytesIO()
        Image.fromarray(_solid(0, 64)).save(buf, format="JPEG")
        for k in range(3):
            w.write_message(CAMERA_TOPIC.format("wrist"), comp, {"format": "jpeg", "data": buf.getvalue()},
                            log_time=k * NS // 10)
            w.write_message("/joint_states", js, {"name": STATE_NAMES, "position": [0.0] * 4}, log_time=k * NS // 10)
        w.finish()
    with pytest.raises(DatasetError, match=r"/camera/agentview/image_raw/compressed.*'/joint_states'"):
        import_recordings([path], tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    assert main(["import", "--out", str(tmp_path / "ds"), str(path)]) == 2


def test_topic_map_rejects_unknown_keys_and_keeps_defaults_for_the_rest():
    with pytest.raises(DatasetError, match="unknown keys"):
        resolve_topic_map({"/cam": "observation.images.top"})
    merged = resolve_topic_map({"/my_cam/compressed": IMAGE_KEY.format("agentview")})
    assert merged["/my_cam/compressed"] == IMAGE_KEY.format("agentview")
    assert CAMERA_TOPIC.format("agentview") not in merged and merged["/joint_states"] == "observation.state"


# ---------------------------------------------------------------------------------------------------------------
# Recordings the project did not write: rosbag2 (SQLite) folders and ROS 1 bags written with `rosbags`, damaged
# files, and output folders that hold someone else's files.
# ---------------------------------------------------------------------------------------------------------------


def _write_bag(frames: dict, path: Path, kind: str, start_ns: int = START_NS) -> Path:
    """One dataset episode as a rosbag2 SQLite folder (`kind="rosbag2"`) or a ROS 1 bag, the default topics."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    msg_types = {**{CAMERA_TOPIC.format(c): "sensor_msgs/msg/CompressedImage" for c in CAMERAS},
                 "/joint_states": "sensor_msgs/msg/JointState", "/action": "std_msgs/msg/Float64MultiArray",
                 "/task": "std_msgs/msg/String"}

    def header(ns: int, frame_id: str = ""):
        stamp_ = T["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp_, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp_, frame_id=frame_id)

    def messages():
        n = len(frames["observation.state"])
        yield "/task", start_ns, T["std_msgs/msg/String"](data=frames["task"])
        for t in range(n):
            ns = start_ns + t * NS // 10
            for cam in CAMERAS:
                buf = io.BytesIO()
                Image.fromarray(frames[IMAGE_KEY.format(cam)][t]).save(buf, format="PNG")
                yield CAMERA_TOPIC.format(cam), ns, T["sensor_msgs/msg/CompressedImage"](
                    header=header(ns, cam), format="png", data=np.frombuffer(buf.getvalue(), np.uint8))
            yield "/joint_states", ns, T["sensor_msgs/msg/JointState"](
                header=header(ns), name=STATE_NAMES, position=frames["observation.state"][t].astype(np.float64),
                velocity=np.zeros(0), effort=np.zeros(0))
            layout = T["std_msgs/msg/MultiArrayLayout"](
                dim=[T["std_msgs/msg/MultiArrayDimension"](label="action", size=4, stride=4)], data_offset=0)
            yield "/action", ns, T["std_msgs/msg/Float64MultiArray"](
                layout=layout, data=frames["action"][t].astype(np.float64))

    if ros1:
        from rosbags.rosbag1 import Writer as Ros1Writer

        writer, serialize = Ros1Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Ros2Writer

        writer, serialize = Ros2Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3), ts.serialize_cdr
    with writer:
        conns = {topic: writer.add_connection(topic, mt, typestore=ts) for topic, mt in msg_types.items()}
        for topic, ns, msg in messages():
            writer.write(conns[topic], ns, serialize(msg, msg_types[topic]))
    return path


@pytest.mark.parametrize("kind", ["rosbag2", "db3", "bare_db3", "ros1"])
def test_rosbag2_folder_db3_file_and_ros1_bag_import_like_mcap(source, tmp_path, kind):
    """Recordings written by `rosbags` (not by this project) import to the same episode the dataset holds."""
    ref = source["frames"][0]
    if kind == "ros1":
        rec = _write_bag(ref, tmp_path / "ep0.bag", "ros1")
    else:
        folder = _write_bag(ref, tmp_path / "ep0_bag", "rosbag2")
        assert (folder / "metadata.yaml").is_file()
        rec = folder if kind == "rosbag2" else next(folder.glob("*.db3"))
        if kind == "bare_db3":  # the storage file alone, its metadata.yaml left behind
            rec = Path(shutil.copy(rec, tmp_path / "alone.db3"))
    out = tmp_path / "ds"
    assert main(["import", "--out", str(out), str(rec)]) == 0
    ds = open_dataset(out, required=["observation.state", "action"])
    assert ds.meta.fps == 10 and ds.meta.total_episodes == 1
    got = _frames(ds, 0)
    assert got["task"] == source["episodes"][0].instruction
    np.testing.assert_allclose(got["observation.state"], ref["observation.state"], atol=1e-6)
    np.testing.assert_allclose(got["action"], ref["action"], atol=1e-6)
    for cam in CAMERAS:  # PNG in the bag: only the dataset's video codec separates the two
        key = IMAGE_KEY.format(cam)
        assert got[key].shape == ref[key].shape and np.abs(got[key].astype(int) - ref[key].astype(int)).mean() < 6


def test_import_never_deletes_what_it_did_not_create(exported, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("field notes")
    assert main(["import", "--out", str(out), str(exported[0])]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["import", "--overwrite", "--out", str(out), str(exported[0])]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and (out / "notes.txt").read_text() == "field notes"
    assert not (tmp_path / "mine.partial").exists()
    # a LeRobot dataset there: refused without --overwrite, replaced with it
    ds_root = tmp_path / "ds"
    assert import_recordings([exported[0]], ds_root) == 1
    with pytest.raises(DatasetError, match="--overwrite"):
        import_recordings([exported[1]], ds_root)
    assert open_dataset(ds_root).meta.total_episodes == 1
    assert import_recordings(exported, ds_root, overwrite=True) == 2
    assert open_dataset(ds_root).meta.total_episodes == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "mine"]  # no .partial, no old copy left
    # a foreign folder sitting where the build would go is not removed either
    (tmp_path / "new.partial").mkdir()
    (tmp_path / "new.partial" / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="new.partial"):
        import_recordings([exported[0]], tmp_path / "new")
    assert (tmp_path / "new.partial" / "keep.txt").exists() and not (tmp_path / "new").exists()


def test_failed_multi_file_import_cleans_up_its_partial(exported, tmp_path):
    bad = tmp_path / "bad.mcap"
    data = exported[1].read_bytes()
    bad.write_bytes(data[:8] + b"\x00" * 64 + data[-8:])  # intact magics around a corrupt body
    with pytest.raises(DatasetError, match="bad.mcap"):
        import_recordings([exported[0], bad], tmp_path / "ds")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap"]  # neither ds nor ds.partial


def test_damaged_and_foreign_files_are_one_line_errors(exported, tmp_path, capsys):
    data = exported[0].read_bytes()
    cases = {
        "truncated.mcap": (data[: len(data) // 2], r"truncated MCAP.*mcap recover"),
        "empty.mcap": (b"", r"is empty \(0 bytes\)"),
        "random.mcap": (bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)), "not a recording"),
        "notes.txt": (b"hello", "not a recording"),
    }
    for name, (content, pattern) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(DatasetError, match=pattern):
            import_recordings([tmp_path / name], tmp_path / "ds")
        assert main(["import", "--out", str(tmp_path / "ds"), str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and name in err and "\n" not in err, err
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "a.mcap").write_bytes(data)
    with pytest.raises(DatasetError, match="without metadata.yaml.*a.mcap"):
        import_recordings([tmp_path / "folder"], tmp_path / "ds")
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ds.partial").exists()
