"""What users see and what survives a crash: experiment logging, progress, a quiet encoder, temp-file sweeps."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _configs import foca_cfg, policy_cfg
from omegaconf import OmegaConf

from dreamfoca.interop.lerobot_train import parse_progress, parse_update_seconds
from dreamfoca.pipeline import dag
from dreamfoca.pipeline.config import load_config, parse_cli
from dreamfoca.policy.data import PolicyData
from dreamfoca.policy.model import VLA
from dreamfoca.policy.train import policy_optimisation, train_policy
from dreamfoca.tracking import Tracker, make_tracker

REPO = Path(__file__).resolve().parents[1]


def _events(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Scalars of a TensorBoard log dir read back with TensorBoard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_training_loop_logs_every_step_to_tensorboard(tmp_path):
    n, length = 48, 12
    g = torch.Generator().manual_seed(0)
    starts = np.arange(4) * length
    data = PolicyData(grids=torch.randn(n, 2, 32, 8, 8, generator=g), state=torch.randn(n, 4, generator=g),
                      action=torch.randn(n, 4, generator=g).clamp(-1, 1),
                      roi=torch.tensor([0.2, 0.2, 0.7, 0.7]).expand(n, 2, 4).clone(), starts=starts,
                      ends=starts + length, instructions=[f"task {i}" for i in range(4)], task_ids=np.arange(4))
    tracker = Tracker(backend="tensorboard", log_dir=tmp_path / "tb")
    model = VLA(policy_cfg("fm+imp", hidden=32, heads=2, layers=1, expert_layers=1))
    history = train_policy(model, data, policy_optimisation(6, 1e-3), 4, 0, frozenset({"fm", "imp"}),
                           foca_cfg(k_max=4), None, log=lambda s: None, track=tracker.writer("policy"))
    tracker.close()
    events = _events(tmp_path / "tb")
    assert set(events) == {"policy/fm", "policy/imp", "policy/total", "policy/lr"}
    assert [s for s, _ in events["policy/total"]] == list(range(6))
    np.testing.assert_allclose([v for _, v in events["policy/total"]], history["total"], rtol=1e-6)
    assert events["policy/lr"][0][1] > 0


def test_runner_tracking_is_runtime_and_lives_outside_the_stage_dir(tmp_path, toy_tracking_rule):
    outputs = tmp_path / "out"
    plain, _ = load_config(parse_cli([]))
    logged, _ = load_config(parse_cli(["tracking.backend=tensorboard"]))
    first = dag.plan("toy_tracked", plain, outputs)
    assert dag.plan("toy_tracked", logged, outputs)[0].out_dir == first[0].out_dir  # not hashed
    dag.execute(dag.plan("toy_tracked", logged, outputs), logged)
    stage_dir = first[0].out_dir
    assert sorted(p.name for p in stage_dir.iterdir()) == ["done.json", "log.txt", "value.txt"]
    events = _events(outputs / "tracking" / "toy_tracked" / first[0].hash)
    assert events == {"toy/loss": [(0, 3.0), (1, 1.5)]}
    untracked = make_tracker(OmegaConf.create({"backend": "none"}), outputs, "x", "h", {})
    assert untracked.writer("toy") is None


@pytest.fixture
def toy_tracking_rule(monkeypatch):
    def run(ctx):
        track = ctx.tracker.writer("toy")
        for step, loss in enumerate((3.0, 1.5)):
            track(step, {"loss": loss})
        (ctx.out_dir / "value.txt").write_text("1")

    monkeypatch.setattr(dag, "RULES", {})
    dag.register(dag.Rule(name="toy_tracked", run=run, keys=("seed",), outputs=("value.txt",)))


def test_a_rerun_sweeps_what_killed_writers_left_and_keeps_the_caches(tmp_path):
    d = tmp_path / "stage"
    (d / "episode_cache").mkdir(parents=True)
    keep = [d / "episode_cache" / "task_0.npz", d / "metrics.json", d / ".hidden_but_ours"]
    junk = [d / ".metrics.json.tmp4242", d / "episode_cache" / ".task_1.npz.tmp17", d / ".preview.mp4.tmp99.mp4"]
    for p in keep + junk:
        p.write_text("x")
    (d / ".dataset.old123").mkdir()
    (d / ".dataset.old123" / "meta").mkdir()
    swept = dag.sweep_temporaries(d)
    assert sorted(p.name for p in swept) == sorted([*(p.name for p in junk), ".dataset.old123"])
    assert all(p.exists() for p in keep) and not any(p.exists() for p in junk)
    assert not (d / ".dataset.old123").exists()


def test_lerobot_train_log_lines_become_progress():
    line = ("INFO 2026-12-14 10:00:00 lerobot_train.py:365 step:1K smpl:8K ep:40 epch:1.50 loss:0.512 grdn:12.345 "
            "lr:1.0e-04 updt_s:0.250 data_s:0.010")
    assert parse_progress(line) == (1000, {"loss": 0.512, "grad_norm": 12.345, "lr": 1e-4})
    assert parse_progress("INFO Creating dataset") is None
    assert parse_update_seconds(line) == [(1000, 0.25, 0.01)]
    assert parse_progress(line.replace("step:1K", "step:950"))[0] == 950


def test_dataset_writing_shows_progress_and_no_encoder_log(tmp_path):
    """A fresh process writes a 3-episode dataset: one bar counting episodes, no SVT-AV1 lines."""
    code = ("import sys; from pathlib import Path; from dreamfoca.data.lerobot_io import write_dataset;"
            "from dreamfoca.data.recording import record_episode; from dreamfoca.sim.env import TabletopEnv;"
            "env = TabletopEnv('goal_push_blue_front', image_size=64);"
            "eps = [record_episode(env, seed=s) for s in range(3)];"
            "print(write_dataset(eps, Path(sys.argv[1]), 64, total=3, desc='demo set'))")
    env = {k: v for k, v in os.environ.items() if k != "SVT_LOG"}
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "ds")], cwd=REPO, capture_output=True,
                          text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().endswith("3")
    assert "demo set: 100%" in done.stderr and "3/3" in done.stderr
    assert "Svt[" not in done.stderr and "Map:" not in done.stderr and "[mp4 @" not in done.stderr


def test_wandb_backend_writes_an_offline_run(tmp_path):
    """A stage's tracker as a fresh process uses it (the runner's processes are separate from the other tests')."""
    code = ("from pathlib import Path; from dreamfoca.tracking import Tracker\n"
            f"t = Tracker(backend='wandb', log_dir=Path({str(tmp_path / 'wb')!r}), run_name='idm-abc', "
            "project='dreamfoca', wandb_mode='offline', config={'idm': {'steps': 3}})\n"
            "track = t.writer('idm')\n"
            "for step in range(3):\n    track(step, {'loss': 1.0 / (step + 1)})\n"
            "t.close()\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300,
                   env={**os.environ, "WANDB_SILENT": "true"})
    (run,) = (tmp_path / "wb" / "wandb").glob("offline-run-*/run-*.wandb")  # offline: nothing left the machine
    # wandb's service process writes the run file; under load its records can land just after finish() returns
    deadline = time.time() + 60
    while b"idm/loss" not in run.read_bytes() and time.time() < deadline:
        time.sleep(0.5)
    blob = run.read_bytes()
    assert b"idm/loss" in blob and b"idm-abc" in blob


def test_preview_videos_are_written_without_encoder_statistics(tmp_path):
    code = ("import numpy as np; from dreamfoca.data.preview import write_preview_mp4;"
            "f = np.zeros((12, 64, 64, 3), np.uint8); f[:, 20:40, 20:40] = 200;"
            "write_preview_mp4({'agentview': f, 'wrist': f}, 'clip.mp4', 10)")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    import av

    with av.open(str(tmp_path / "clip.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 12
    assert "libx264" not in done.stderr and "kb/s" not in done.stderr, done.stderr[-500:]
