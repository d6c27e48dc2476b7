"""Stage `demos` end to end: the LeRobot dataset, regimes, eval seeds, bad input, kill -9 and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dreamfoca.data.frames import load_video_frames
from dreamfoca.data.lerobot_io import DatasetError, open_dataset, write_dataset
from dreamfoca.data.recording import record_episode
from dreamfoca.pipeline.cli import main
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.tasks import TARGET_TASKS

REPO = Path(__file__).resolve().parents[1]
KEYS = ["observation.images.agentview", "observation.images.wrist", "observation.state", "action",
        "observation.roi.agentview", "observation.roi.wrist"]


def _rows(stage_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (stage_dir / "episodes.jsonl").read_text().splitlines()]


def test_dataset_loads_with_future_frames_and_action_chunks(smoke_demos):
    ds = open_dataset(smoke_demos / "dataset", required=KEYS, video_backend="pyav", delta_timestamps={
        "observation.images.agentview": [0.0, 0.5, 1.0],
        "observation.images.wrist": [0.0, 1.0],
        "action": [i / 10 for i in range(8)],
    })
    assert ds.num_episodes == 3 * len(TARGET_TASKS)
    item = ds[5]
    assert item["observation.images.agentview"].shape == (3, 3, 64, 64)
    assert item["observation.images.wrist"].shape == (2, 3, 64, 64)
    assert item["action"].shape == (8, 4) and item["observation.state"].shape == (4,)
    assert item["observation.roi.agentview"].shape == (4,)
    assert set(ds.meta.tasks.index) == {t.instruction for t in TARGET_TASKS.values()}
    # the dataset's actions are the recorded expert's, frame for frame
    row = _rows(smoke_demos)[0]
    ep = record_episode(TabletopEnv(row["task_name"]), row["seed"])
    start = int(ds.meta.episodes[0]["dataset_from_index"])
    np.testing.assert_allclose(ds.hf_dataset[start + 3]["action"], ep.action[3], atol=1e-6)
    frame = (ds[start + 3]["observation.images.agentview"][0].numpy().transpose(1, 2, 0) * 255)
    assert np.abs(frame - ep.images["agentview"][3]).mean() < 10  # lossy video, same picture


def test_regimes_are_nested_and_eval_seeds_disjoint(smoke_demos):
    regimes = json.loads((smoke_demos / "regimes.json").read_text())["regimes"]
    r10, r40, r100 = (set(regimes[k]) for k in ("10", "40", "100"))
    assert r10 <= r40 <= r100 and len(r100) == 3 * len(TARGET_TASKS)
    rows = _rows(smoke_demos)
    tasks_in_r10 = {rows[i]["task_name"] for i in r10}
    assert tasks_in_r10 == set(TARGET_TASKS)  # every task keeps at least one demo
    eval_info = json.loads((smoke_demos / "eval_seeds.json").read_text())
    demo_seeds = {r["seed"] for r in rows}
    lo, hi = eval_info["demo_seed_range"]
    assert demo_seeds <= set(range(lo, hi))
    assert not set(eval_info["seeds"]) & set(range(lo, hi))
    stats = json.loads((smoke_demos / "expert_stats.json").read_text())
    assert all(s["success_rate"] >= 0.75 for s in stats.values())


def test_rerun_skips_the_done_stage(smoke_demos, capsys):
    outputs = smoke_demos.parents[1]
    before = (smoke_demos / "done.json").stat().st_mtime_ns
    start = time.time()
    assert main(["stage=demos", "profile=smoke", f"outputs={outputs}"]) == 0
    assert "done     demos" in capsys.readouterr().out
    assert time.time() - start < 5 and (smoke_demos / "done.json").stat().st_mtime_ns == before


def test_missing_path_missing_keys_and_corrupt_video_are_clear_errors(smoke_demos, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a LeRobot"):
        open_dataset(tmp_path)
    with pytest.raises(DatasetError, match="lacks features"):
        open_dataset(smoke_demos / "dataset", required=["observation.images.top"])
    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(smoke_demos / "dataset", broken)
    video = sorted((broken / "videos" / "observation.images.wrist").rglob("*.mp4"))[0]
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="corrupt|truncated"):
        open_dataset(broken)


def _launch(outputs: Path, log: Path) -> subprocess.Popen:
    args = [sys.executable, str(REPO / "runner.py"), "stage=demos", "profile=smoke", "workers=1",
            "demos.tasks=[object_red_plate,goal_push_blue_front]", "demos.episodes_per_task=4", f"outputs={outputs}"]
    return subprocess.Popen(args, cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT, env=os.environ.copy())


def _wait_for(predicate, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError("the run finished before it could be interrupted")
        time.sleep(0.05)
    raise AssertionError("timed out waiting for the run to reach the interruption point")


def test_video_files_roll_over_and_decode_to_the_same_frames(tmp_path):
    """Episodes written into many small video files (each camera's mp4 rolls over at `video_file_mb`) decode to
    the same frames, through our sequential decoder and LeRobot's own per-item reader, as one file holding all."""
    env = TabletopEnv("goal_push_blue_front", image_size=64)
    eps = [record_episode(env, seed=s) for s in range(4)]
    assert write_dataset(eps, tmp_path / "many", 64, video_file_mb=0.01) == 4
    assert write_dataset(eps, tmp_path / "one", 64, video_file_mb=200) == 4
    many, one = open_dataset(tmp_path / "many"), open_dataset(tmp_path / "one")
    key = KEYS[0]
    files = {label: {int(e[f"videos/{key}/file_index"]) for e in ds.meta.episodes}
             for label, ds in (("many", many), ("one", one))}
    assert len(files["many"]) == 4 and files["one"] == {0}
    for k in KEYS[:2]:
        frames = load_video_frames(many, k)
        assert np.array_equal(frames, load_video_frames(one, k))
        assert frames.shape == (sum(len(e) for e in eps), 64, 64, 3)
    last = len(many) - 1
    assert np.array_equal(many[last][KEYS[0]].numpy(), one[last][KEYS[0]].numpy())


@pytest.mark.parametrize("phase", ["generating", "writing"])
def test_kill_9_then_rerun_gives_a_complete_dataset(tmp_path, phase):
    outputs = tmp_path / "outputs"
    proc = _launch(outputs, tmp_path / "first.log")

    def stage_dir() -> Path | None:
        dirs = list((outputs / "demos").glob("*")) if (outputs / "demos").exists() else []
        return dirs[0] if dirs else None

    if phase == "generating":
        _wait_for(lambda: stage_dir() is not None and len(list(stage_dir().rglob("*.npz"))) >= 2, proc)
    else:
        _wait_for(lambda: stage_dir() is not None and (stage_dir() / "dataset.partial").exists(), proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    d = stage_dir()
    assert not (d / "done.json").exists()
    cached = len(list(d.rglob("*.npz")))

    rerun = _launch(outputs, tmp_path / "second.log")
    assert rerun.wait(timeout=300) == 0, (tmp_path / "second.log").read_text()[-2000:]
    assert (d / "done.json").exists() and not (d / "dataset.partial").exists()
    ds = open_dataset(d / "dataset", required=KEYS)
    rows = _rows(d)
    assert ds.num_episodes == 8 == len(rows)
    assert [(r["task_name"], r["seed"]) for r in rows] == \
        [(t, s) for t in ("object_red_plate", "goal_push_blue_front") for s in range(4)]
    assert ds.meta.total_frames == sum(r["length"] for r in rows)
    last_run = (d / "log.txt").read_text().rsplit("start demos", 1)[1]
    assert last_run.count(": ok (") == 8 - cached  # the resumed run recorded only what was missing
