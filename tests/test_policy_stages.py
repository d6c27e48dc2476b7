"""Policy stages end to end on the smoke profile: train, evaluate closed-loop, phases, DDP, failure modes."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from _configs import foca_cfg, policy_cfg, vision_cfg

from dreamfoca.data.lerobot_io import DatasetError
from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.policy.data import PolicyData, load_policy_data
from dreamfoca.policy.model import VLA
from dreamfoca.policy.train import policy_optimisation, train_policy
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.training import Optimisation, TrainingDiverged, fit

REPO = Path(__file__).resolve().parents[1]


def _stage_dirs(outputs: Path, stage: str) -> list[Path]:
    return sorted(p for p in (outputs / stage).iterdir() if (p / "done.json").exists())


FOCA_EVAL = ["stage=evaluate", "profile=smoke", "evaluate.policy=foca"]


@pytest.fixture(scope="module")
def foca_eval(smoke_demos) -> Path:
    outputs = smoke_demos.parents[1]
    assert main([*FOCA_EVAL, f"outputs={outputs}"]) == 0
    return outputs


def test_evaluate_reports_every_task_with_wilson_intervals_and_videos(foca_eval, smoke_demos):
    ev = stage_dir(FOCA_EVAL, "evaluate", foca_eval)
    m = json.loads((ev / "metrics.json").read_text())
    assert set(m["per_task"]) == set(TARGET_TASKS)
    seeds = json.loads((smoke_demos / "eval_seeds.json").read_text())
    assert m["seeds"] == seeds["seeds"][:5] and min(m["seeds"]) >= seeds["demo_seed_range"][1]
    for task, row in m["per_task"].items():
        assert row["trials"] == 5
        lo, hi = row["ci95"]
        assert 0.0 <= lo <= row["success_rate"] <= hi <= 1.0
        assert row["mean_steps"] <= m["horizons"][task]
    assert m["trials"] == 50 and 0.0 <= m["mean_success"] <= 1.0
    with open(ev / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 50 and sum(int(r["success"]) for r in rows) == m["successes"]
    videos = sorted((ev / "videos").glob("*.mp4"))
    assert len(videos) == 4 and [v.name for v in videos] == m["videos"]
    with av.open(str(videos[0])) as c:
        frames = sum(1 for _ in c.decode(video=0))
    task = videos[0].name.split("_seed")[0]
    steps = {int(r["seed"]): int(r["steps"]) for r in rows if r["task"] == task}
    assert frames == steps[int(videos[0].name.split("_seed")[1].split("_")[0])] + 1


def test_foca_starts_from_the_base_vla_and_adds_only_foca_parameters(foca_eval):
    base = stage_dir(FOCA_EVAL, "pretrain_policy", foca_eval)
    foca = stage_dir(FOCA_EVAL, "foca", foca_eval)
    mb = json.loads((base / "metrics.json").read_text())
    mf = json.loads((foca / "metrics.json").read_text())
    assert mf["losses"] == ["exp", "fm", "imp"] and mf["init"] == "pretrained"
    assert mf["parameters"] - mf["foca_parameters"] == mb["parameters"] > 0 and mf["foca_parameters"] > 0
    done = json.loads((foca / "done.json").read_text())
    assert done["upstream"]["pretrain_policy"] == str(base)
    assert not (foca / "train_state.pt").exists()  # the resume state is dropped once the policy is written
    assert all(np.isfinite(v) for v in mf["final_loss"].values())


def test_scratch_init_does_not_need_the_base(foca_eval, capsys):
    assert main(["stage=baseline", "profile=smoke", f"outputs={foca_eval}", "policy.init=scratch",
                 "dry_run=true"]) == 0
    plan = capsys.readouterr().out
    assert "baseline" in plan and "pretrain_policy" not in plan


def test_phase1_on_synthetic_videos_then_phase2_on_demos(smoke_synth):
    assert main(["stage=phase2", "profile=smoke", f"outputs={smoke_synth}"]) == 0
    args = ["stage=phase2", "profile=smoke"]
    p1 = json.loads((stage_dir(args, "phase1", smoke_synth) / "metrics.json").read_text())
    p2 = json.loads((stage_dir(args, "phase2", smoke_synth) / "metrics.json").read_text())
    assert p1["losses"] == ["imp"] and "fm" not in p1["final_loss"]
    synth_dir = stage_dir(args, "synthesize", smoke_synth)
    synth_info = json.loads((synth_dir / "dataset" / "meta" / "info.json").read_text())
    assert p1["train_frames"] == synth_info["total_frames"]
    assert p2["losses"] == ["fm", "imp"] and p2["init"] == "phase1"
    assert p2["parameters"] == p1["parameters"]


def test_phase1_from_scratch_takes_its_state_statistics_from_the_regimes_demos(smoke_synth):
    """Synthetic videos carry no proprio state: a from-scratch phase 1 normalises state like the real demos that
    phase 2 trains on, and needs no base VLA."""
    import pyarrow.parquet as pq

    from dreamfoca.policy.checkpoint import load_policy

    args = ["stage=phase1", "profile=smoke", f"outputs={smoke_synth}", "policy.init=scratch"]
    assert main(args) == 0
    p1 = stage_dir(args, "phase1", smoke_synth)
    upstream = json.loads((p1 / "done.json").read_text())["upstream"]
    assert "pretrain_policy" not in upstream and "demos" in upstream
    demos = Path(upstream["demos"])
    episodes = json.loads((demos / "regimes.json").read_text())["regimes"]["100"]
    files = [str(f) for f in sorted((demos / "dataset" / "data").rglob("*.parquet"))]
    table = pq.read_table(files, columns=["episode_index", "observation.state"]).to_pydict()
    rows = zip(table["episode_index"], table["observation.state"], strict=True)
    states = torch.tensor([state for episode, state in rows if episode in episodes])
    model, extra = load_policy(p1 / "policy.pt")
    assert extra["init"] == "scratch"
    torch.testing.assert_close(model.state_mean, states.mean(0))
    torch.testing.assert_close(model.state_std, states.std(0).clamp_min(1e-3))


def test_phase1_refuses_an_action_loss(smoke_synth, capsys):
    assert main(["stage=phase1", "profile=smoke", f"outputs={smoke_synth}", "phase1.losses=imp+fm"]) == 2
    assert "no actions" in capsys.readouterr().err


def test_an_anchored_phase1_stays_near_the_base_and_refuses_random_init(smoke_synth, capsys):
    """phase1.anchor pulls the base VLA's parameters back (FOCA's new ones are free): the anchored phase 1 ends
    nearer the base than the free one, records its anchor, and from random init is refused before anything runs."""
    from dreamfoca.policy.checkpoint import load_policy

    def drift(args: list[str]) -> tuple[float, dict]:
        assert main(args) == 0
        model, extra = load_policy(stage_dir(args, "phase1", smoke_synth) / "policy.pt")
        base, _ = load_policy(stage_dir(args, "pretrain_policy", smoke_synth) / "policy.pt")
        ref = base.state_dict()
        sq = sum(((v - ref[k]) ** 2).sum().item() for k, v in model.state_dict().items() if k in ref)
        return sq ** 0.5, extra

    common = ["stage=phase1", "profile=smoke", f"outputs={smoke_synth}"]
    free, free_extra = drift(common)
    held, extra = drift([*common, "phase1.anchor=500"])
    assert extra["anchor"] == 500 and "anchor" not in free_extra
    assert 0 < held < 0.5 * free, (held, free)
    assert main([*common, "policy.init=scratch", "phase1.anchor=500"]) == 2
    assert "set phase1.anchor=null" in capsys.readouterr().err


def test_anchor_bounds_the_drift_a_steady_push_causes_and_resumes_toward_the_same_start(tmp_path):
    """A loss with a constant gradient moves a parameter one Adam step (lr_t) per update; the anchor's pull of
    lr_t · anchor · drift stops it near 1 / anchor, where without the anchor it walks ~ sum(lr_t). A run resumed
    from its state pulls toward the original start, so it ends like the uninterrupted one."""
    class Interrupt(Exception):
        pass

    def run(anchor: float | None, state: Path | None = None, stop: int | None = None) -> float:
        w = torch.nn.Parameter(torch.zeros(1))
        net = torch.nn.Module()
        net.w = w  # every run rebuilds the same start, as a policy stage rebuilds the base VLA

        def track(s: int, _values: dict) -> None:
            if s == stop:
                raise Interrupt
        opt = Optimisation(steps=400, lr=1e-2, schedule="warmup_cosine", warmup=0.05, clip=None, fused=False,
                           weight_decay=0.0, checkpoint_every=50, pull=anchor)
        loss = lambda _batch: (-w.sum(), {"loss": -w.sum()})  # noqa: E731
        fit(net, loss, lambda r: None, opt, np.random.default_rng(0), state_path=state, track=track)
        return float(w)

    free, held = run(None), run(20.0)
    assert free > 1.5  # about sum(lr_t) = 0.01 x 400 x ~0.5
    assert 0.8 / 20 < held < 1.0 / 20, held
    with pytest.raises(Interrupt):
        run(20.0, tmp_path / "s.pt", stop=120)
    assert run(20.0, tmp_path / "s.pt") == pytest.approx(held, abs=1e-6)


def test_explicit_loss_without_boxes_is_a_clear_error(smoke_demos, tmp_path):
    """A dataset without observation.roi.*: explicit -> error naming the fix; implicit falls back (logged)."""
    from dreamfoca.data.lerobot_io import write_dataset
    from dreamfoca.data.recording import record_episode
    from dreamfoca.sim.env import TabletopEnv
    from dreamfoca.vision.encoder import FrozenVision

    env = TabletopEnv("object_red_plate", image_size=64, max_steps=80)
    ep = record_episode(env, 7)
    root = tmp_path / "no_roi"
    write_dataset([ep], root, 64, with_roi=False)
    vision = FrozenVision(vision_cfg())
    with pytest.raises(DatasetError, match="explicit FOCA loss needs interaction boxes"):
        load_policy_data(root, vision, "v0", tmp_path / "cache", need_roi=True)
    data = load_policy_data(root, vision, "v0", tmp_path / "cache", need_roi=False)
    assert data.roi is None and data.frames == len(ep)


def _toy_data(n_episodes: int = 6, length: int = 12, nan_episode: int | None = None) -> PolicyData:
    g = torch.Generator().manual_seed(0)
    n = n_episodes * length
    action = torch.randn(n, 4, generator=g).clamp(-1, 1)
    if nan_episode is not None:
        action[nan_episode * length:(nan_episode + 1) * length] = float("nan")
    starts = np.arange(n_episodes) * length
    return PolicyData(grids=torch.randn(n, 2, 32, 8, 8, generator=g), state=torch.randn(n, 4, generator=g),
                      action=action, roi=torch.tensor([0.2, 0.2, 0.7, 0.7]).expand(n, 2, 4).clone(),
                      starts=starts, ends=starts + length, instructions=[f"task {i % 3}" for i in range(n_episodes)],
                      task_ids=np.arange(n_episodes) % 3)


TOY = policy_cfg("fm+exp+imp", hidden=32, heads=2, layers=1, expert_layers=1, n_exp=4, roi_grid=2)
FOCA = foca_cfg(k_max=4)
TERMS = frozenset({"fm", "exp", "imp"})


def test_resume_gives_the_same_parameters_as_an_uninterrupted_run(tmp_path):
    data = _toy_data()
    spec = policy_optimisation(16, 1e-3, checkpoint_every=8, log_every=1)
    torch.manual_seed(0)
    straight = VLA(TOY)
    train_policy(straight, data, spec, 8, 0, TERMS, FOCA, tmp_path / "a.pt",
                 log=lambda s: None)

    class Interrupt(Exception):
        pass

    def stop_after_checkpoint(msg: str) -> None:
        if " step 10 " in msg:
            raise Interrupt
    torch.manual_seed(0)
    first = VLA(TOY)
    with pytest.raises(Interrupt):
        train_policy(first, data, spec, 8, 0, TERMS, FOCA, tmp_path / "b.pt",
                     log=stop_after_checkpoint)
    assert torch.load(tmp_path / "b.pt", weights_only=False)["step"] == 8
    torch.manual_seed(123)  # a fresh process: different init, overwritten by the checkpoint
    resumed = VLA(TOY)
    history = train_policy(resumed, data, spec, 8, 0, TERMS, FOCA, tmp_path / "b.pt",
                           log=lambda s: None)
    assert len(history["total"]) == 16
    for (name, a), b in zip(straight.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_a_time_based_resume_state_bounds_what_a_kill_loses(tmp_path):
    """With no step interval, `checkpoint_seconds` alone writes the resume states: at 0 s after every step, so a
    run stopped during step 5 resumes from step 5 and ends with the uninterrupted weights; by steps alone a kill
    before the end leaves no state at all."""
    class Interrupt(Exception):
        pass

    def stop_at(step: int):
        def track(s: int, _values: dict) -> None:
            if s == step:
                raise Interrupt
        return track

    x, y = torch.randn(32, 3, generator=torch.Generator().manual_seed(0)), torch.randn(32, 1)

    def run(state: Path | None, seconds: float | None, track=None) -> torch.nn.Linear:
        torch.manual_seed(0)
        net = torch.nn.Linear(3, 1)

        def objective(idx: np.ndarray):
            loss = torch.nn.functional.mse_loss(net(x[idx]), y[idx])
            return loss, {"loss": loss}
        opt = Optimisation(steps=8, lr=1e-2, schedule="warmup_cosine", warmup=0.1, clip=1.0, fused=False,
                           checkpoint_every=None, checkpoint_seconds=seconds)
        fit(net, objective, lambda r: r.integers(0, 32, 8), opt, np.random.default_rng(0), state_path=state,
            track=track)
        return net

    straight = run(None, None)
    with pytest.raises(Interrupt):
        run(tmp_path / "steps.pt", None, stop_at(5))
    assert not (tmp_path / "steps.pt").exists()
    with pytest.raises(Interrupt):
        run(tmp_path / "timed.pt", 0.0, stop_at(5))
    assert torch.load(tmp_path / "timed.pt", weights_only=False)["step"] == 5
    resumed = run(tmp_path / "timed.pt", 0.0)
    assert torch.equal(straight.weight, resumed.weight) and torch.equal(straight.bias, resumed.bias)
    torch.manual_seed(0)
    assert not torch.equal(straight.weight, torch.nn.Linear(3, 1).weight)  # and training did move them


def test_bf16_training_warns_where_the_cpu_has_no_native_bfloat16():
    """bfloat16 autocast on a CPU that only emulates it logs one warning naming the fix; float32 never does, and on
    a CPU with AVX-512 BF16 or AMX neither does bf16."""
    from dreamfoca.training import native_bf16

    x, y = torch.randn(16, 3, generator=torch.Generator().manual_seed(0)), torch.randn(16, 1)
    for precision in (None, "bf16"):
        net, lines = torch.nn.Linear(3, 1), []

        def objective(idx: np.ndarray, net=net):
            loss = torch.nn.functional.mse_loss(net(x[idx]), y[idx])
            return loss, {"loss": loss}
        opt = Optimisation(steps=2, lr=1e-2, schedule="warmup_cosine", warmup=0.1, clip=None, fused=False,
                           autocast=precision)
        fit(net, objective, lambda r: r.integers(0, 16, 4), opt, np.random.default_rng(0), log=lines.append,
            desc="toy")
        warned = [ln for ln in lines if "without native bfloat16" in ln]
        expected = precision == "bf16" and not native_bf16(torch.device("cpu"))
        assert len(warned) == expected, lines
        if expected:
            assert warned[0].startswith("toy: warning:") and "worldmodel.precision=null" in warned[0]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    data = _toy_data(n_episodes=40, nan_episode=39)
    spec = policy_optimisation(200, 1e-3, checkpoint_every=1, log_every=1000)
    state = tmp_path / "state.pt"
    with pytest.raises(TrainingDiverged, match=r"loss became nan at step (\d+)") as err:
        train_policy(VLA(TOY), data, spec, 2, 0, frozenset({"fm"}), None, state, log=lambda s: None)
    failed_at = int(str(err.value).split("at step ")[1].split(";")[0])
    assert failed_at > 0, "the toy set-up should fail after at least one good step"
    kept = torch.load(state, weights_only=False)
    assert kept["step"] == failed_at
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())
    assert "policy.lr" in str(err.value)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes_keep_parameters_in_sync(foca_eval):
    """torchrun with 2 gloo processes: the baseline trains under DDP and both ranks end with equal weights."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", str(REPO / "runner.py"), "stage=baseline", "profile=smoke",
           f"outputs={foca_eval}", "policy.steps=12", "policy.checkpoint_every=6"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = [json.loads((d / "metrics.json").read_text()) for d in _stage_dirs(foca_eval, "baseline")]
    (m,) = [r for r in runs if r["steps"] == 12]
    assert m["world_size"] == 2
    assert m["ddp_param_max_abs_diff"] == 0.0
    assert all(np.isfinite(v) for v in m["final_loss"].values())


def test_rollout_results_do_not_depend_on_how_many_envs_step_together(foca_eval):
    """evaluate.envs is a runtime key (unhashed): per-trial noise streams make it unable to change outcomes."""
    from dreamfoca.artifacts import Pretrain
    from dreamfoca.eval.rollout import Trial, run_trials
    from dreamfoca.policy.checkpoint import load_policy

    policy, _ = load_policy(stage_dir(FOCA_EVAL, "foca", foca_eval) / "policy.pt")
    vision = Pretrain(stage_dir(FOCA_EVAL, "pretrain", foca_eval)).vision
    tasks = ["object_red_plate", "goal_push_blue_front"]
    horizons = dict.fromkeys(tasks, 12)

    def outcome(at_once: int):
        trials = [Trial(t, 1_000_000 + s) for t in tasks for s in range(3)]
        run_trials(policy, vision, trials, horizons, 64, 4, 4, record={0}, seed=3, envs_at_once=at_once)
        return [(t.success, t.steps) for t in trials], trials[0].frames["agentview"]

    (a, frames_a), (b, frames_b) = outcome(2), outcome(6)
    assert a == b
    assert len(frames_a) == len(frames_b) == a[0][1] + 1
    # a batch of 2 and a batch of 6 may round the policy's matmuls differently in the last bits, which can move
    # the hand by micrometres and flip an edge pixel; the trajectories must still render the same scene
    changed = [np.mean(np.any(x != y, axis=-1)) for x, y in zip(frames_a, frames_b, strict=True)]
    assert max(changed) < 0.01, changed
