"""IDM labelling, the IGM branch and the ablation grid on the smoke profile."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _configs import idm_cfg

from dreamfoca.idm.label import LabellingError, label_video
from dreamfoca.idm.model import InverseDynamics
from dreamfoca.pipeline.cli import main, stage_dir


class WindowIndexIDM(InverseDynamics):
    """Predicts, for the window starting at keyframe j, the constant action (j, 10j, -j, 1): a known answer."""

    def predict(self, pair, steps=10, generator=None):
        j = torch.arange(len(pair), dtype=torch.float32)
        row = torch.stack([j, 10 * j, -j, torch.ones_like(j)], dim=1)
        return row[:, None].expand(-1, self.cfg.horizon, -1).clone()

    def predict_state(self, pair):
        return torch.arange(len(pair), dtype=torch.float32)[:, None].expand(-1, 4).clone()


def test_oracle_video_label_error_compares_window_labels_with_the_true_actions():
    from dreamfoca.idm.label import label_error

    idm = WindowIndexIDM(idm_cfg(channels=4, horizon=2))
    lat = torch.zeros(9, 2, 4, 8, 8)  # 9 control steps -> keyframes 0, 2, 4, 6, 8 -> labels for steps 0..8
    j = np.arange(9) // 2
    truth = np.stack([j, 10 * j, -j, np.ones(9)], axis=1).astype(np.float32)
    exact = label_error(idm, [(lat, truth)], stride=2, labels="chunk")
    assert exact["mae_xyz"] == pytest.approx(0.0) and exact["magnitude_ratio_xyz"] == pytest.approx(1.0)
    still = label_error(idm, [(lat, np.zeros_like(truth))], stride=2, labels="chunk")
    n = 8  # the final label only repeats its neighbour and is not scored
    assert still["mae_xyz"] == pytest.approx(np.mean(12 * j[:n] / 3)) and still["mae_gripper"] == pytest.approx(1.0)


def test_sliding_window_labels_average_the_overlapping_windows():
    idm = WindowIndexIDM(idm_cfg(horizon=4))
    keyframes = torch.zeros(5, 2, 32, 8, 8)
    actions, states = label_video(idm, keyframes, stride=2, labels="chunk")
    assert actions.shape == (9, 4) and states.shape == (9, 4)
    # control step c is covered by windows j with 2j <= c < 2j + 4 (and j < 5): the mean of those j
    for c in range(8):
        covering = [j for j in range(5) if 2 * j <= c < 2 * j + 4]
        assert actions[c, 0] == pytest.approx(np.mean(covering))
        assert actions[c, 1] == pytest.approx(10 * np.mean(covering))
    assert np.array_equal(actions[8], actions[7])  # the last frame repeats the previous action
    assert states[:, 0].tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4]  # held between keyframes


def test_labelling_rejects_a_horizon_between_keyframes():
    with pytest.raises(LabellingError, match="multiple of the video stride"):
        label_video(InverseDynamics(idm_cfg(horizon=5)), torch.zeros(4, 2, 32, 8, 8), stride=2, labels="state")
    with pytest.raises(LabellingError, match="unknown labels 'poses'"):
        label_video(InverseDynamics(idm_cfg(horizon=4)), torch.zeros(4, 2, 32, 8, 8), stride=2, labels="poses")


class HandPathIDM(WindowIndexIDM):
    """Reads the hand at keyframe j at x = 1 cm · j, y = −3 cm · j², z = 10 cm: a known path."""

    def predict_state(self, pair):
        j = torch.arange(len(pair), dtype=torch.float32)
        return torch.stack([0.01 * j, -0.03 * j ** 2, torch.full_like(j, 0.1), torch.zeros_like(j)], dim=1)


def test_state_labels_command_the_hand_path_the_idm_reads_between_keyframes():
    """Each control step between keyframes j and j+1 commands half the read displacement, in units of
    MAX_DELTA divided by the follow gain, clipped to the action range; the gripper keeps the chunks' labels."""
    from dreamfoca.sim.env import MAX_DELTA

    idm = HandPathIDM(idm_cfg(horizon=4))
    idm.follow_gain.fill_(0.8)
    keyframes = torch.zeros(4, 2, 32, 8, 8)
    actions, _ = label_video(idm, keyframes, stride=2, labels="state")
    chunk, _ = label_video(idm, keyframes, stride=2, labels="chunk")
    assert actions.shape == (7, 4)
    for c in range(6):
        j = c // 2
        assert actions[c, 0] == pytest.approx(0.01 / (2 * MAX_DELTA * 0.8))  # 0.25 per step
        dy = -0.03 * ((j + 1) ** 2 - j ** 2) / (2 * MAX_DELTA * 0.8)        # -0.75, then -2.25 -> -1, ...
        assert actions[c, 1] == pytest.approx(max(dy, -1.0)) and actions[c, 2] == pytest.approx(0.0)
    assert np.array_equal(actions[6], actions[5]) and np.array_equal(actions[:, 3], chunk[:, 3])
    assert not np.allclose(actions[:, :3], chunk[:, :3])


def test_planned_labels_move_the_hand_along_the_plan_and_keep_the_videos_gripper():
    """A plan 2 cm lower per keyframe than the read path: its labels command that path, the gripper stays the
    video's state labelling, and a plan of another length than the video is a clear error."""
    from dreamfoca.idm.label import planned_labels
    from dreamfoca.sim.env import MAX_DELTA

    idm = HandPathIDM(idm_cfg(horizon=4))
    idm.follow_gain.fill_(0.8)
    keyframes = torch.zeros(4, 2, 32, 8, 8)
    state, _ = label_video(idm, keyframes, stride=2, labels="state")
    j = np.arange(4, dtype=np.float32)
    plan = np.stack([0.01 * j, -0.03 * j ** 2, 0.1 - 0.02 * j, np.zeros(4, np.float32)], axis=1)
    actions, states = planned_labels(idm, keyframes, plan, stride=2)
    assert actions.shape == state.shape == states.shape == (7, 4)
    np.testing.assert_array_equal(states, plan[[0, 0, 1, 1, 2, 2, 3]])  # the plan's states, held over the stride
    np.testing.assert_allclose(actions[:, :2], state[:, :2], atol=1e-6)  # x and y as read
    np.testing.assert_allclose(actions[:6, 2], -0.02 / (2 * MAX_DELTA * 0.8), rtol=1e-5)  # -0.5 per step
    assert np.array_equal(actions[6], actions[5]) and np.array_equal(actions[:, 3], state[:, 3])
    with pytest.raises(LabellingError, match="a plan of 3 keyframes for a video of 4"):
        planned_labels(idm, keyframes, plan[:3], stride=2)


def test_plan_labels_of_an_expert_episode_follow_its_recorded_hand_path():
    """`episode_replay_jobs` with labels `plan`: a held-out episode's video is labelled with the hand path it was
    recorded along (its states every stride steps, cut with the video), whatever the IDM reads; an unknown path is a
    clear error."""
    from dreamfoca.data.recording import record_episode
    from dreamfoca.idm.label import episode_replay_jobs, idm_labeller, path_actions
    from dreamfoca.sim.env import TabletopEnv

    idm = HandPathIDM(idm_cfg(horizon=4))
    idm.follow_gain.fill_(0.9)
    ep = record_episode(TabletopEnv("object_red_plate", max_steps=60), seed=3)
    latents = torch.zeros(len(ep.state), 2, 32, 8, 8)
    for cap in (None, 5):
        (job,) = episode_replay_jobs(idm, [ep], [latents], stride=2, labels="plan", seed=0, keyframes=cap)
        path = ep.state[::2][: None if cap is None else cap + 1]
        assert job.actions.shape == ((len(path) - 1) * 2 + 1, 4) and job.instruction == ep.instruction
        np.testing.assert_allclose(job.actions[:-1, :3], path_actions(torch.from_numpy(path[:, :3]), 2, 0.9).numpy(),
                                   rtol=1e-6)
    (read,) = episode_replay_jobs(idm, [ep], [latents], stride=2, labels="state", seed=0, keyframes=5)
    assert not np.allclose(read.actions[:, :3], job.actions[:, :3])  # the IDM reads another path
    with pytest.raises(LabellingError, match="need the hand path each video was made from"):
        idm_labeller(idm, 2, "plan", 0)


def test_a_recorded_hand_path_replays_as_planned_labels_and_a_flattened_one_does_not():
    """The expert's recorded hand states at every second step as the plan, with the IDM's gripper swapped for the
    recorded one: the replay achieves the instruction; the same plan held at its first height does not."""
    from dreamfoca.data.recording import record_episode
    from dreamfoca.eval.replay import ReplayJob, replay
    from dreamfoca.idm.label import path_actions
    from dreamfoca.sim.env import TabletopEnv

    ep = record_episode(TabletopEnv("object_red_plate", max_steps=200), seed=5)
    gain = 0.94
    path = torch.from_numpy(ep.state[::2, :3].copy())
    actions = np.zeros((2 * (len(path) - 1), 4), np.float32)
    actions[:, :3] = path_actions(path, 2, gain).numpy()
    actions[:, 3] = ep.action[: len(actions), 3]
    assert replay(ReplayJob("object_red_plate", 5, ep.instruction, actions)).achieved
    flat = path.clone()
    flat[:, 2] = path[0, 2]
    actions[:, :3] = path_actions(flat, 2, gain).numpy()
    assert not replay(ReplayJob("object_red_plate", 5, ep.instruction, actions)).achieved


class DescentIDM(WindowIndexIDM):
    """Reads the hand descending 2 cm per keyframe until keyframe 4, then rising; its chunks open the gripper
    (-1) in the windows before keyframe 2 and close it (+1) from there: a close labelled mid-descent."""

    def predict(self, pair, steps=10, generator=None):
        out = super().predict(pair, steps, generator)
        out[:2, :, 3] = -1.0
        return out

    def predict_state(self, pair):
        j = torch.arange(len(pair), dtype=torch.float32)
        z = 0.2 - 0.02 * torch.minimum(j, 8 - j)
        return torch.stack([torch.zeros_like(j), torch.zeros_like(j), z, torch.zeros_like(j)], dim=1)


def test_grasp_labels_close_where_the_read_hand_path_bottoms_out():
    """A control step's gripper is the mean of the windows covering it (2j <= c < 2j + H), so the chunks first
    close (> 0) at step 4, 6 or 8 for the horizon H = 2, 4 or 8. The read hand is lowest at keyframe 4 (step 8):
    within H steps of the close for H = 4 and 8, where the close moves there; for H = 2 the lowest point in
    reach is keyframe 3 (step 6). The hand path is the state labels' either way."""
    keyframes = torch.zeros(8, 2, 32, 8, 8)
    for horizon, state_close, grasp_close in ((2, 4, 6), (4, 6, 8), (8, 8, 8)):
        idm = DescentIDM(idm_cfg(horizon=horizon))
        state, _ = label_video(idm, keyframes, stride=2, labels="state")
        grasp, held = label_video(idm, keyframes, stride=2, labels="grasp")
        assert np.array_equal(grasp[:, :3], state[:, :3])
        assert int(np.flatnonzero(state[:, 3] > 0)[0]) == state_close
        assert int(np.flatnonzero(grasp[:, 3] > 0)[0]) == grasp_close
        assert np.all(grasp[:grasp_close, 3] <= 0) and np.array_equal(grasp[grasp_close:, 3], state[grasp_close:, 3])
        assert held[grasp_close, 2] == pytest.approx(held[state_close:state_close + horizon + 1, 2].min())


def test_close_at_bottom_leaves_a_gripper_that_never_opens_or_never_closes_again():
    from dreamfoca.idm.label import close_at_bottom

    height = np.array([0.3, 0.2, 0.1, 0.05, 0.2])
    for grip in ([1, 1, 1, 1, 1], [1, -1, -1, -1, -1]):
        actions = np.zeros((5, 4), dtype=np.float32)
        actions[:, 3] = grip
        close_at_bottom(actions, height, window=4)
        assert actions[:, 3].tolist() == grip
    actions = np.zeros((5, 4), dtype=np.float32)
    actions[:, 3] = [-1, 1, 1, -1, 1]  # a close at step 1; the lowest height within 2 steps is step 3's
    close_at_bottom(actions, height, window=2)
    assert actions[:, 3].tolist() == [-1, -1, -1, -1, 1]


def test_follow_gain_is_the_hands_displacement_per_commanded_metre_within_episodes():
    """Two episodes whose hand moves 0.9 · MAX_DELTA · a per step; the jump between them is not a step."""
    from dreamfoca.idm.train import follow_gain
    from dreamfoca.policy.data import PolicyData
    from dreamfoca.sim.env import MAX_DELTA

    g = np.random.default_rng(0)
    action = g.uniform(-1, 1, (10, 4)).astype(np.float32)
    state = np.zeros((10, 4), np.float32)
    for lo, hi, origin in ((0, 6, 0.0), (6, 10, 5.0)):  # the second episode starts 5 m away
        state[lo, :3] = origin
        for t in range(lo + 1, hi):
            state[t, :3] = state[t - 1, :3] + 0.9 * MAX_DELTA * action[t - 1, :3]
    data = PolicyData(grids=torch.zeros(10, 2, 1, 1, 1), state=torch.from_numpy(state),
                      action=torch.from_numpy(action), roi=None, starts=np.array([0, 6]), ends=np.array([6, 10]),
                      instructions=["a", "b"], task_ids=np.array([0, 1]))
    assert follow_gain(data) == pytest.approx(0.9, abs=1e-5)  # float32 states


def test_blurred_frames_are_seeded_and_smear_detail_up_to_their_sigma():
    """A one-pixel checkerboard: sigma 0 leaves it, blur flattens it, the same seed blurs alike."""
    from dreamfoca.data.frames import blurred

    board = (np.indices((16, 16)).sum(0) % 2 * 255).astype(np.uint8)
    frames = np.repeat(np.stack([board] * 3, -1)[None], 8, axis=0)
    assert np.array_equal(blurred(frames, 0.0, seed=0), frames)
    soft = blurred(frames, 3.0, seed=0)
    assert np.array_equal(soft, blurred(frames, 3.0, seed=0))
    assert not np.array_equal(soft, blurred(frames, 3.0, seed=1))
    contrast = soft.astype(float).std(axis=(1, 2, 3))
    assert contrast.min() < 30 and contrast.max() > contrast.min() + 10  # each frame its own sigma, up to 3 px


def test_idm_batches_read_half_their_pairs_from_the_degraded_frames_and_keep_the_targets():
    from dreamfoca.idm.train import DEGRADED_SHARE, idm_batch
    from dreamfoca.policy.data import PolicyData

    n = 40
    data = PolicyData(grids=torch.arange(n, dtype=torch.float32).view(n, 1, 1, 1, 1).expand(n, 2, 1, 1, 1),
                      state=torch.randn(n, 4), action=torch.randn(n, 4), roi=None, starts=np.array([0, 25]),
                      ends=np.array([25, 40]), instructions=["a", "b"], task_ids=np.array([0, 1]))
    degraded = -1.0 - data.grids  # every degraded frame is told apart from its sharp one by its sign
    sharp = idm_batch(data, 2000, 4, np.random.default_rng(0))
    mixed = idm_batch(data, 2000, 4, np.random.default_rng(0), degraded)
    assert all(torch.equal(a, b) for a, b in zip(sharp[1:], mixed[1:], strict=True))  # actions, mask, state
    neg = mixed[0][:, :, 0, 0, 0, 0] < 0  # (B, 2): which frame of each pair was read degraded
    assert torch.equal(neg[:, 0], neg[:, 1])  # both frames of a pair alike
    assert float(neg[:, 0].float().mean()) == pytest.approx(DEGRADED_SHARE, abs=0.04)
    assert torch.equal(torch.where(mixed[0] < 0, -1.0 - mixed[0], mixed[0]), sharp[0])  # the same frames


def test_idm_learns_actions_from_frame_pairs():
    """Regression IDM on a toy world where the future feature is the present plus the summed actions."""
    torch.manual_seed(0)
    idm = InverseDynamics(idm_cfg(horizon=2, hidden=32, heads=2, layers=1))
    opt = torch.optim.Adam(idm.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)

    def sample(n):
        x0 = torch.randn(n, 2, 32, 8, 8, generator=g)
        a = torch.rand(n, 2, 4, generator=g) * 2 - 1
        x1 = x0.clone()
        x1[:, :, :4] += a.sum(1)[:, None, :, None, None]
        return torch.stack([x0, x1], 1), a
    for _ in range(400):
        pair, a = sample(64)
        loss = idm.loss(pair, a, torch.ones(64, 2, dtype=torch.bool))
        opt.zero_grad()
        loss.backward()
        opt.step()
    pair, a = sample(256)
    err = (idm.predict(pair).sum(1) - a.sum(1)).abs().mean()
    assert float(err) < 0.25 * float(a.sum(1).abs().mean())


def _done(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if (p / "done.json").exists())


def test_smoke_ablation_report_traces_every_number_to_a_cell(smoke_synth):
    outputs = smoke_synth
    assert main(["stage=ablate", "profile=smoke", f"outputs={outputs}"]) == 0
    ab = stage_dir(["stage=ablate", "profile=smoke"], "ablate", outputs)
    with open(ab / "results.csv") as f:
        rows = list(csv.DictReader(f))
    methods = {"baseline", "igm", "foca_imp", "foca_dg", "foca_full"}
    assert {r["method"] for r in rows} == methods
    assert len(rows) == 5 * 10  # five methods x ten tasks, one regime, one seed
    cells = json.loads((ab / "cells.json").read_text())
    assert len(cells) == 5
    for r in rows:
        assert not Path(r["evaluate_dir"]).is_absolute() and r["evaluate_dir"].startswith("evaluate/")
        ev = json.loads((outputs / r["evaluate_dir"] / "metrics.json").read_text())
        task = ev["per_task"][r["task"]]
        assert int(r["successes"]) == task["successes"] and int(r["trials"]) == task["trials"]
        assert outputs / r["policy_dir"] == Path(ev["policy_dir"])
    # the five methods are five different trained policies
    assert len({c["policy_dir"] for c in cells}) == 5
    report = (ab / "report.md").read_text()
    for label in ("baseline", "IGM (DreamGen)", "FOCA(Imp)", "FOCA(D.G.)", "FOCA(full)"):
        assert f"| {label} |" in report
    for c in cells:
        assert c["evaluate_dir"] in report
    # every method against the baseline on the same trials, FOCA(D.G.) and IGM against FOCA(Imp), FOCA(D.G.)
    # against IGM
    paired = [ln for ln in report.split("## Paired differences")[1].split("\n## ")[0].splitlines()
              if ln.startswith("| ") and "verdict" not in ln]
    assert [ln.split(" | ")[:2] for ln in paired] == [
        ["| IGM (DreamGen)", "baseline"], ["| FOCA(Imp)", "baseline"], ["| FOCA(D.G.)", "baseline"],
        ["| FOCA(full)", "baseline"], ["| FOCA(D.G.)", "FOCA(Imp)"], ["| IGM (DreamGen)", "FOCA(Imp)"],
        ["| FOCA(D.G.)", "IGM (DreamGen)"]]
    assert all(any(v in ln for v in ("better", "worse", "not separated")) and "| 50 |" in ln for ln in paired)
    # compute: each cell lists the stages it planned with the seconds of their build (one attempt each here, so
    # done.json's); the total counts
    # every distinct stage dir once (shared upstream stages are not double-counted)
    for c in cells:
        assert c["stages"][-1]["dir"] == c["evaluate_dir"] and c["stages"][-1]["stage"] == "evaluate"
        for st in c["stages"]:
            assert st["seconds"] == json.loads((outputs / st["dir"] / "done.json").read_text())["seconds"] > 0
    distinct = {st["dir"]: st["seconds"] for c in cells for st in c["stages"]}
    assert len(distinct) < sum(len(c["stages"]) for c in cells)
    assert f"total from nothing: {sum(distinct.values()) / 60:.1f} min." in report
    assert (ab / "success_by_method.png").stat().st_size > 0 and (ab / "per_task_regime100.png").exists()
    igm_dir = outputs / next(c for c in cells if c["method"] == "igm")["policy_dir"]
    igm = json.loads((igm_dir / "metrics.json").read_text())
    assert igm["pseudo_episodes"] > 0 and igm["synthetic_fraction"] == 0.5
    replay = igm["replay_consistency"]  # every labelled video replayed in the simulator, per instruction
    assert replay["videos"] == igm["pseudo_episodes"] == sum(v["videos"] for v in replay["per_instruction"].values())
    assert 0 <= replay["achieved"] <= replay["videos"] and replay["grasp_height_cm"]["videos"] <= replay["videos"]
    idm = json.loads((_done(outputs / "idm")[0] / "metrics.json").read_text())
    assert not any((d / "train_state.pt").exists() for d in _done(outputs / "idm"))  # dropped once idm.pt is written
    assert igm["labels"] == "state" and 0.5 < idm["follow_gain"] < 1.0  # the actuators lag the commanded target
    for split in ("heldout_real", "heldout_reconstructed"):
        assert np.isfinite(idm[split]["mae_xyz"]) and idm[split]["magnitude_ratio_xyz"] >= 0
    assert set(idm["heldout_labels"]) == {"chunk", "state", "grasp"}
    for labelled in idm["heldout_labels"].values():
        oracle = labelled["oracle_video_labels"]
        assert np.isfinite(oracle["mae_xyz"]) and oracle["stride"] == 2
        for replayed in (labelled["replay_real"], labelled["replay_reconstructed"]):
            assert replayed["videos"] == idm["heldout_episodes"] and 0 <= replayed["achieved"] <= replayed["videos"]
    # rerunning the grid reuses every cell: every stage of every cell is planned as done
    assert main(["stage=ablate", "profile=smoke", f"outputs={outputs}", "force=true"]) == 0
    cell_lines = [ln for ln in (ab / "log.txt").read_text().splitlines() if " cell " in ln]
    assert len(cell_lines) == 5
    assert all("=missing" not in ln and "=stale" not in ln and "evaluate=done" in ln for ln in cell_lines)


def test_ablate_dry_run_lists_cells_and_seeds_share_the_upstream(smoke_synth, capfd):
    assert main(["stage=ablate", "profile=smoke", f"outputs={smoke_synth}"]) == 0  # seed 0's grid (cached)
    capfd.readouterr()
    assert main(["stage=ablate", "profile=smoke", "seeds=2", "dry_run=true", f"outputs={smoke_synth}"]) == 0
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("cell ")]
    assert len(lines) == 10
    seed1 = [ln for ln in lines if " seed 1:" in ln]
    assert len(seed1) == 5
    for ln in seed1:
        for shared in ("pretrain=done", "demos=done", "pretrain_policy=done"):
            assert shared in ln, ln
        assert "evaluate=missing" in ln
    assert "synthesize=done" in next(ln for ln in seed1 if ln.startswith("cell foca_dg"))
    assert "idm=missing" in next(ln for ln in seed1 if ln.startswith("cell igm"))


def test_a_grid_over_regimes_plots_success_against_the_demos_per_task(smoke_synth):
    """`ablate.regimes=[40,100]`: one cell per regime on the nested demo subsets, and the success-vs-demos
    curve at each regime's demos per task (what regimes.json holds)."""
    from dreamfoca.artifacts import Demos
    from dreamfoca.data.regimes import regime_size

    outputs = smoke_synth
    args = ["stage=ablate", "profile=smoke", "ablate.methods=[baseline]", "ablate.regimes=[40,100]"]
    assert main([*args, f"outputs={outputs}"]) == 0
    ab = stage_dir(args, "ablate", outputs)
    with open(ab / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted({int(r["regime"]) for r in rows}) == [40, 100] and len(rows) == 2 * 10
    assert len({r["policy_dir"] for r in rows}) == 2  # a policy per regime
    demos = Demos(stage_dir(["stage=demos", "profile=smoke"], "demos", outputs))  # the cells' demos
    for g, per_task in ((40, 2), (100, 3)):  # smoke: 3 demos per task
        assert regime_size(g, 3) == per_task and len(demos.regime(g)) == 10 * per_task
    assert regime_size(10, 3) == 1 and regime_size(10, 50) == 5
    assert (ab / "success_vs_demos.png").stat().st_size > 0


def test_baseline_scratch_is_the_from_random_init_control_of_a_pretrained_grid(tmp_path):
    """Under policy.init=pretrained, `baseline_scratch` is the same recipe without the base VLA (so no
    pretrain_policy upstream); under scratch it is the baseline's own cell."""
    from dreamfoca.pipeline.config import load_config
    from stages.ablate import cell

    for init, same in (("pretrained", False), ("scratch", True)):
        c, _ = load_config({"profile": "smoke", "policy.init": init})
        stages = {m: cell(c, m, 10, 0, tmp_path)[2] for m in ("baseline", "baseline_scratch")}
        assert (stages["baseline"][-1].out_dir == stages["baseline_scratch"][-1].out_dir) is same
        assert any(p.rule.name == "pretrain_policy" for p in stages["baseline"]) is not same
        assert not any(p.rule.name == "pretrain_policy" for p in stages["baseline_scratch"])


ORACLE_GRID = ["baseline", "foca_dg", "foca_dg_oracle", "foca_cotrain", "foca_cotrain_oracle", "igm", "igm_oracle",
               "igm_real"]


def test_oracle_videos_cotraining_and_igm_arms_in_the_smoke_grid(smoke_synth):
    from dreamfoca.data.generate import load_episode
    from dreamfoca.data.lerobot_io import open_dataset

    outputs = smoke_synth
    args = ["stage=ablate", "profile=smoke", f"ablate.methods=[{','.join(ORACLE_GRID)}]", f"outputs={outputs}"]
    assert main(args) == 0
    ab = stage_dir(args, "ablate", outputs)
    with open(ab / "results.csv") as f:
        assert {r["method"] for r in csv.DictReader(f)} == set(ORACLE_GRID)
    report = (ab / "report.md").read_text()
    paired = [ln for ln in report.split("## Paired differences")[1].split("\n## ")[0].splitlines()
              if ln.startswith("| ") and "verdict" not in ln]
    # every method against the baseline; D.G. vs its oracle, co-train's oracle vs co-train, co-train vs D.G., D.G. vs
    # IGM, IGM vs its oracle and vs its real-video labels (the pairs with FOCA(Imp) need a method this grid lacks)
    assert len(paired) == 7 + 6
    assert any(ln.startswith("| FOCA(D.G.) | IGM (DreamGen) |") for ln in paired)
    assert all(ln.count("[") == 1 and any(v in ln for v in ("better", "worse", "not separated")) for ln in paired)
    assert any(ln.startswith("| FOCA(D.G.) | FOCA(D.G.) oracle videos |") for ln in paired)

    # the oracle synthesis: simulator frames from each plan entry's demo initial state, the synthetic schema
    smoke = ["profile=smoke", f"outputs={outputs}"]
    oracle = stage_dir(["stage=synthesize", *smoke, "synthesize.source=oracle"], "synthesize", outputs)
    world = stage_dir(["stage=synthesize", *smoke], "synthesize", outputs)
    stats = json.loads((oracle / "synth_stats.json").read_text())
    assert stats["source"] == "oracle" and stats["video_model_hash"] is None and stats["fps"] == 5
    ds, ref = open_dataset(oracle / "dataset"), open_dataset(world / "dataset")
    assert "action" not in ds.meta.features and "observation.state" not in ds.meta.features
    assert set(ds.meta.features) == set(ref.meta.features) and ds.meta.fps == ref.meta.fps
    demos = stage_dir(["stage=demos", *smoke], "demos", outputs)
    demo_rows = {r["episode_index"]: r for r in map(json.loads, (demos / "episodes.jsonl").read_text().splitlines())}
    rollouts = [json.loads(ln) for ln in (oracle / "all_rollouts.jsonl").read_text().splitlines()]
    assert rollouts and all(r["source"] == "oracle" for r in rollouts)
    for r in rollouts[:3]:
        src = demo_rows[r["source_episode"]]
        first = load_episode(demos / "episode_cache", src["task_name"], src["seed"]).images
        with np.load(oracle / "rollouts" / f"{r['id']}.npz") as z:
            for cam in ("agentview", "wrist"):
                assert np.array_equal(z[f"img_{cam}"][0], first[cam][0])  # the demo's own initial state
            assert len(z["img_agentview"]) > 1 and z["img_agentview"][0].shape == first["agentview"][0].shape
            # the hand path the expert took: its state at every keyframe, from the demo's own first state
            assert z["hand_path"].shape == (len(z["img_agentview"]), 4)
            np.testing.assert_allclose(z["hand_path"][0], load_episode(demos / "episode_cache", src["task_name"],
                                                                       src["seed"]).state[0], atol=1e-6)
    kept_rows = [json.loads(ln) for ln in (oracle / "episodes.jsonl").read_text().splitlines()]
    kept_ids = [r["id"] for r in rollouts if r["kept"]]
    assert kept_rows and len(kept_rows) == len(kept_ids)
    for row, rid in zip(kept_rows, kept_ids, strict=True):
        with np.load(oracle / "rollouts" / f"{rid}.npz") as z:
            np.testing.assert_allclose(row["hand_path"], z["hand_path"], atol=1e-6)
    # co-training keeps the videos in phase 2's minibatches; igm_real labels the regime's own demo videos
    cells = {c["method"]: c for c in json.loads((ab / "cells.json").read_text())}
    cotrain = json.loads((outputs / cells["foca_cotrain"]["policy_dir"] / "metrics.json").read_text())
    assert cotrain["synthetic_fraction"] == 0.25
    real = json.loads((outputs / cells["igm_real"]["policy_dir"] / "metrics.json").read_text())
    assert real["pseudo_source"] == "real" and real["pseudo_episodes"] == len(json.loads(
        (demos / "regimes.json").read_text())["regimes"]["100"])
    assert real["replay_consistency"]["videos"] == real["pseudo_episodes"]


def test_replay_filter_keeps_exactly_the_videos_whose_labels_replay(smoke_synth):
    """Known answer: demo videos labelled with the expert's own actions replay to their instruction, the same
    videos labelled as standing still do not. With the filter only the former become episodes, with their true
    actions and each keyframe held over the stride; without it every video does. Either way all are logged."""
    from dreamfoca.artifacts import Demos, Pretrain
    from dreamfoca.data.frames import load_video_frames
    from dreamfoca.data.lerobot_io import IMAGE_KEY, open_dataset
    from dreamfoca.eval.replay import replay_summary
    from dreamfoca.idm.label import dataset_videos, pseudo_episodes, replay_log
    from dreamfoca.sim.env import CAMERAS

    args = ["stage=igm", "profile=smoke", f"outputs={smoke_synth}"]
    demos, pre = Demos(stage_dir(args, "demos", smoke_synth)), Pretrain(stage_dir(args, "pretrain", smoke_synth))
    ds = open_dataset(demos.dataset, check_videos=False)
    actions = np.asarray(ds.hf_dataset["action"], dtype=np.float32)
    bounds = {k: (int(e["dataset_from_index"]), int(e["dataset_to_index"])) for k, e in enumerate(ds.meta.episodes)}
    rows = {r["episode_index"]: {**r, "source_task": r["task_name"], "demo_seed": int(r["seed"])} for r in demos.rows}
    picked, stride = list(rows)[:4], 2

    def label(k, keyframes):  # the expert's actions for even videos, standing still for odd ones
        truth = actions[bounds[k][0]:bounds[k][1]][:(len(keyframes) - 1) * stride + 1]
        return (truth if k % 2 == 0 else np.zeros_like(truth)), np.zeros_like(truth)

    runs = {}
    for replay_filter in (True, False):
        videos = dataset_videos(demos.dataset, pre.vision, pre.vision_hash, smoke_synth / "_cache" / "features", picked,
                                stride)
        log = []
        runs[replay_filter] = list(pseudo_episodes(videos, rows, stride, label, replay_filter, log)), log
    kept, log = runs[True]
    assert [v.index for v in log] == picked and [v.achieved for v in log] == [k % 2 == 0 for k in picked]
    assert [v.kept for v in log] == [v.achieved for v in log] and runs[False][1][0].speed == log[0].speed
    # the expert's motion grasps on the way to its success; standing still never closes the gripper
    assert [v.replay.grasp_height is not None for v in log] == [k % 2 == 0 for k in picked]
    grasps = replay_summary((v.instruction, v.replay) for v in log)["grasp_height_cm"]
    heights = [100 * v.replay.grasp_height for v in log if v.replay.grasp_height is not None]
    assert grasps["videos"] == len(heights) and grasps["mean"] == round(float(np.mean(heights)), 2)
    assert [e.meta["source_episode"] for e in kept] == [k for k in picked if k % 2 == 0]
    cam = CAMERAS[0]
    frames = load_video_frames(ds, IMAGE_KEY.format(cam))
    for e in kept:
        k = e.meta["source_episode"]
        lo = bounds[k][0]
        t = np.arange(len(e.action))
        assert np.array_equal(e.action, actions[lo:lo + len(t)]) and e.instruction == rows[k]["instruction"]
        assert np.array_equal(e.images[cam], frames[lo + t // stride * stride])  # keyframes held over the stride
    everything, every_log = runs[False]
    assert [e.meta["source_episode"] for e in everything] == picked and all(v.kept for v in every_log)
    assert [v.achieved for v in every_log] == [v.achieved for v in log]
    videos = dataset_videos(demos.dataset, pre.vision, pre.vision_hash, smoke_synth / "_cache" / "features", picked,
                            stride)
    assert [(v.index, v.achieved) for v in replay_log(videos, rows, label)] == \
        [(v.index, v.achieved) for v in log]  # the same replays, with nothing written


def test_igm_replay_filter_that_keeps_nothing_is_a_one_line_error(smoke_synth, capfd):
    """At the smoke profile no oracle video's IDM labels replay to its instruction: the filtered stage stops
    with a one-line error naming the fix and is not marked done; the unfiltered stage is untouched."""
    smoke = ["profile=smoke", "synthesize.source=oracle", "igm.pseudo_source=synthetic", f"outputs={smoke_synth}"]
    plain, filtered = ["stage=igm", *smoke], ["stage=igm", *smoke, "igm.replay_filter=true"]
    assert main(plain) == 0
    every = json.loads((stage_dir(plain, "igm", smoke_synth) / "metrics.json").read_text())
    assert every["replay_filter"] is False and every["labelled_videos"] == every["pseudo_episodes"]
    assert every["replay_consistency"]["achieved"] == 0  # the premise of this test
    capfd.readouterr()
    assert main(filtered) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err[-1] == (f"error: none of the {every['labelled_videos']} labelled videos replays to its instruction, "
                       "so igm.replay_filter=true leaves nothing to train on; set igm.replay_filter=null")
    out = stage_dir(filtered, "igm", smoke_synth)
    assert out != stage_dir(plain, "igm", smoke_synth) and not (out / "done.json").exists()


def test_igm_plan_labels_move_the_hand_along_the_path_each_video_was_made_from(smoke_synth):
    """igm.labels=plan on the oracle's videos: each pseudo-labelled episode commands the hand along the path its
    expert took (the video's `hand_path`), and its states are that path, each keyframe held over the stride."""
    from dreamfoca.artifacts import IDMArtifact, Pretrain, Synthetic
    from dreamfoca.data.lerobot_io import numeric_column, open_dataset
    from dreamfoca.idm.label import path_actions

    args = ["stage=igm", "profile=smoke", "synthesize.source=oracle", "igm.labels=plan", f"outputs={smoke_synth}"]
    assert main(args) == 0
    out = stage_dir(args, "igm", smoke_synth)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["labels"] == "plan" and metrics["pseudo_episodes"] == metrics["labelled_videos"] > 0
    paths = Synthetic(stage_dir(args, "synthesize", smoke_synth)).hand_paths()
    gain = float(IDMArtifact(stage_dir(args, "idm", smoke_synth)).load(
        Pretrain(stage_dir(args, "pretrain", smoke_synth)).vision_hash)[0].follow_gain)
    ds = open_dataset(out / "pseudo_dataset", check_videos=False)
    actions, states = numeric_column(ds, "action"), numeric_column(ds, "observation.state")
    stride = metrics["stride"]
    for k, e in enumerate(ds.meta.episodes):
        lo, hi = int(e["dataset_from_index"]), int(e["dataset_to_index"])
        path = paths[k]
        assert hi - lo == (len(path) - 1) * stride + 1
        expected = path_actions(torch.from_numpy(path[:, :3]), stride, gain).numpy()
        np.testing.assert_allclose(actions[lo:hi - 1, :3], expected, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(states[lo:hi], path[np.minimum(np.arange(hi - lo) // stride, len(path) - 1)],
                                   atol=1e-6)


def test_phase1_replay_filter_that_keeps_nothing_is_a_one_line_error(smoke_synth, capfd):
    """The same premise for FOCA's phase 1: the filter labels every kept video with the regime's IDM (planned as
    a need only with the filter), and with no replay achieving its instruction it stops with a one-line error."""
    from dreamfoca.artifacts import Synthetic

    smoke = ["profile=smoke", "synthesize.source=oracle", f"outputs={smoke_synth}"]
    filtered = ["stage=phase1", *smoke, "phase1.replay_filter=true"]
    kept = Synthetic(stage_dir(filtered, "synthesize", smoke_synth))
    capfd.readouterr()
    assert main(filtered) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err[-1] == (f"error: none of the {kept.stats['kept']} kept videos replays to its instruction, so "
                       "phase1.replay_filter=true leaves nothing to train on; set phase1.replay_filter=null")
    out = stage_dir(filtered, "phase1", smoke_synth)
    assert out != stage_dir(["stage=phase1", *smoke], "phase1", smoke_synth) and not (out / "done.json").exists()


def test_idm_blur_trains_on_a_blurred_copy_of_the_same_frames(smoke_synth):
    """`idm.blur` re-keys the idm stage, encodes a blurred copy of every training frame once (its own cache
    entry), and leaves the sharp features as they were; null (the default) is the IDM without it."""
    outputs = smoke_synth
    args = ["stage=idm", "profile=smoke", "idm.blur=2"]
    assert main([*args, f"outputs={outputs}"]) == 0
    blurred_dir = stage_dir(args, "idm", outputs)
    assert blurred_dir != stage_dir(["stage=idm", "profile=smoke"], "idm", outputs)
    assert json.loads((blurred_dir / "metrics.json").read_text())["blur"] == 2
    cache = outputs / "_cache" / "features"
    soft = sorted(cache.glob("features_*_blur2.pt"))
    assert len(soft) == 2  # play and demos
    for path in soft:
        sharp = torch.load(path.with_name(path.name.replace("_blur2", "")))
        blurred = torch.load(path)
        assert [t.shape for t in sharp] == [t.shape for t in blurred]
        assert not torch.equal(torch.cat(sharp), torch.cat(blurred))
