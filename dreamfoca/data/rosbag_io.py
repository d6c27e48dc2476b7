"""Read robot recordings through `rosbags`: MCAP files, rosbag2 folders (SQLite or MCAP storage), ROS 1 bags.

`read_streams` gives, per wanted topic, the log times (sorted, int64 ns) and the raw serialized messages; only
the messages an import actually uses are deserialized (`Stream.message`), so a 500 Hz joint topic next to a
30 fps camera costs one decode per camera frame, not one per joint message. `latest_at` aligns a stream on a
clock with one vectorised search, so alignment is linear in the recording's length.

A file that is not a readable recording fails before anything is written, with a one-line `DatasetError` that
names the file, says what it is (empty, truncated MCAP, SQLite storage without its folder, ...) and the fix.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dreamfoca.data.lerobot_io import DatasetError

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
ROS1_MAGIC = b"#ROSBAG V2.0"
RECORDING_KINDS = "an MCAP file, a rosbag2 folder (holding metadata.yaml), a rosbag2 .db3 file or a ROS 1 .bag"


@dataclass
class Stream:
    """One topic's messages in log-time order: `times` (int64 ns) and the raw bytes, deserialized on demand."""

    topic: str
    msgtype: str
    times: np.ndarray
    raw: list[bytes]
    _deserialize: Callable[[bytes, str], Any] = field(repr=False, default=None)
    _decoded: dict[int, Any] = field(repr=False, default_factory=dict)

    def latest_at(self, clock: np.ndarray) -> np.ndarray:
        """Per clock time, the index of the latest message logged at or before it, or -1."""
        return np.searchsorted(self.times, clock, side="right") - 1

    def message(self, i: int) -> Any:
        if i not in self._decoded:
            self._decoded[i] = self._deserialize(self.raw[i], self.msgtype)
        return self._decoded[i]


@dataclass
class Recording:
    """What `read_streams` found: the streams of the wanted topics, every topic in the file, MCAP metadata."""

    path: Path
    streams: dict[str, Stream]
    topics: list[str]
    metadata: dict[str, dict[str, str]]


def _head_tail(path: Path, n: int = 16) -> tuple[bytes, bytes, int]:
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(n)
        f.seek(max(0, size - n))
        tail = f.read(n)
    return head, tail, size


def check_recording(path: Path) -> Path:
    """The path AnyReader should open for `path`, or a DatasetError saying what `path` is and what to do."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist; pass {RECORDING_KINDS}")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path
        inside = sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3", ".bag"))
        hint = f"; pass its files instead ({', '.join(inside[:3])}...)" if inside else ""
        raise DatasetError(f"{path} is a folder without metadata.yaml, so not a rosbag2 recording{hint}")
    head, tail, size = _head_tail(path)
    if size == 0:
        raise DatasetError(f"{path} is empty (0 bytes); the recording was never written, record it again")
    if head.startswith(MCAP_MAGIC):
        if not tail.endswith(MCAP_MAGIC):
            raise DatasetError(f"{path} is a truncated MCAP file (the recorder stopped before writing its end); "
                               f"recover its messages with `mcap recover {path} -o {path.stem}-recovered.mcap` "
                               f"and import that")
        if path.suffix != ".mcap":
            raise DatasetError(f"{path} is an MCAP file named {path.suffix or 'without a suffix'}; rename it to "
                               f"{path.stem}.mcap")
        return path
    if head.startswith(SQLITE_MAGIC):
        folder = path.parent
        if (folder / "metadata.yaml").is_file():
            return folder  # the bag's own metadata (topics, QoS, storage files) lives beside it
        if path.suffix != ".db3":
            raise DatasetError(f"{path} is an SQLite file but not named .db3; if it is rosbag2 storage, rename it "
                               f"to {path.stem}.db3")
        return path
    if head.startswith(ROS1_MAGIC):
        if path.suffix != ".bag":
            raise DatasetError(f"{path} is a ROS 1 bag named {path.suffix or 'without a suffix'}; rename it to "
                               f"{path.stem}.bag")
        return path
    raise DatasetError(f"{path} is not a recording (its first bytes are {head[:8]!r}); pass {RECORDING_KINDS}")


def _mcap_metadata(path: Path) -> dict[str, dict[str, str]]:
    """MCAP metadata records (name -> key/value strings) of a file or of the .mcap files of a rosbag2 folder."""
    from mcap.reader import make_reader

    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path] if path.suffix == ".mcap" else []
    out: dict[str, dict[str, str]] = {}
    for f in files:
        with open(f, "rb") as fh:
            for m in make_reader(fh).iter_metadata():
                out.setdefault(m.name, dict(m.metadata))
    return out


def read_streams(path: Path | str, topics: list[str]) -> Recording:
    """The raw messages of `topics` (those the recording has) from any recording `check_recording` accepts."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    target = check_recording(path)
    try:
        # bags without embedded message definitions (older rosbag2 .db3) decode with the standard ROS 2 types
        reader = AnyReader([target], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError) as e:
        raise DatasetError(f"{path} cannot be read as a recording ({e}); check that it is {RECORDING_KINDS}") from e
    try:
        available = sorted(reader.topics)
        conns = [c for c in reader.connections if c.topic in topics]
        times: dict[str, list[int]] = {}
        raw: dict[str, list[bytes]] = {}
        types: dict[str, str] = {}
        for conn, t, data in reader.messages(connections=conns):
            times.setdefault(conn.topic, []).append(t)
            raw.setdefault(conn.topic, []).append(bytes(data))
            types.setdefault(conn.topic, conn.msgtype)
        # the typestore outlives the reader, so messages can be decoded after the file is closed
        store = reader.typestore
        deserialize = store.deserialize_cdr if reader.is2 else store.deserialize_ros1
    except Exception as e:  # noqa: BLE001 - rosbags raises several types for a damaged body
        raise DatasetError(f"{path} is damaged ({type(e).__name__}: {e}); if it is an MCAP file, try "
                           f"`mcap recover {path} -o {path.stem}-recovered.mcap`") from e
    finally:
        reader.close()
    streams = {}
    for topic, ts in times.items():
        t = np.asarray(ts, dtype=np.int64)
        order = np.argsort(t, kind="stable")  # log-time order; equal stamps keep their recorded order
        streams[topic] = Stream(topic, types[topic], t[order], [raw[topic][i] for i in order], deserialize)
    return Recording(path, streams, available, _mcap_metadata(target))
