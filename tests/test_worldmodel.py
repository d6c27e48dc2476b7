"""V, the video world model, its metrics and critic, and the pretrain -> finetune_video -> synthesize chain."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from _configs import video_cfg, vision_cfg

from dreamfoca.data.lerobot_io import DatasetError, open_dataset
from dreamfoca.data.recording import record_episode
from dreamfoca.pipeline.cli import main, stage_dir
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.tasks import SCENES
from dreamfoca.training import Optimisation
from dreamfoca.vision.encoder import CheckpointError, FrozenVision, load_vision, save_vision
from dreamfoca.vision.train import train_vision
from dreamfoca.worldmodel.checkpoint import load_video_model, save_video_model
from dreamfoca.worldmodel.critic import Critic, subgoal_visible_done
from dreamfoca.worldmodel.metrics import moving_mask, psnr, ssim
from dreamfoca.worldmodel.model import Sampling, VideoModel
from dreamfoca.worldmodel.track import HAND_SCALE
from dreamfoca.worldmodel.train import LatentEpisode, make_batch, motion_weights, rollout, train_video_model

REPO = Path(__file__).resolve().parents[1]


def test_vision_grid_pooling_freezing_and_checkpoints(tmp_path):
    v = FrozenVision(vision_cfg(channels=16, width=16))
    grid = v.encode(torch.rand(2, 3, 64, 64))
    assert grid.shape == (2, 16, 8, 8) and v.pool(grid).shape == (2, 16)
    assert not grid.requires_grad  # V never passes gradients to its users
    save_vision(tmp_path / "v.pt", v)
    loaded = load_vision(tmp_path / "v.pt")
    assert all(not p.requires_grad for p in loaded.parameters())
    x = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(loaded.encode(x), v.encode(x))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_vision(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_vision(tmp_path / "missing.pt")


def test_flow_matching_recovers_text_conditioned_targets():
    """Two prompts, two fixed residual patterns: the sampler must reproduce each from noise."""
    torch.manual_seed(0)
    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    model = VideoModel(cfg)
    z0 = torch.zeros(2, 4, 8, 8)
    pattern = {"go left": torch.linspace(-1, 1, 8).repeat(8, 1),
               "go right": torch.linspace(1, -1, 8)[:, None].repeat(1, 8)}
    episodes = []
    for prompt, p in pattern.items():
        frames = torch.stack([z0, z0 + p, z0 + 2 * p])  # (T=3, 2, 4, 8, 8): a straight-line motion
        episodes.append(LatentEpisode(frames, prompt))
    train_video_model(model, episodes, steps=400, batch=16, lr=3e-3, seed=0, desc="toy")
    for prompt, p in pattern.items():
        out = rollout(model, z0[None], [prompt], keyframes=2, sampling=Sampling.euler(10), seed=1)[0]  # (2, 3, 4, 8, 8)
        target = torch.stack([z0, z0 + p, z0 + 2 * p]).transpose(0, 1)
        err = (out[:, 1] - target[:, 1]).abs().mean()
        other = [q for k, q in pattern.items() if k != prompt][0]
        assert err < 0.15, (prompt, float(err))
        assert (out[:, 1] - (z0 + other)).abs().mean() > 4 * err  # the text, not the frame, decides


def test_stochastic_sampling_lands_on_the_prediction_and_is_seeded():
    """A model whose head predicts one fixed residual whatever it sees: every sampler lands on it exactly (the last
    step is x-hat itself). A random model: noise 0 is the Euler sample bit for bit, noise > 0 draws fresh noise
    each step (another sample, the same for the same generator)."""
    torch.manual_seed(0)
    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    model = VideoModel(cfg)
    z0 = torch.randn(1, 2, 4, 8, 8)

    def sample(noise: float | None, steps: int = 6) -> torch.Tensor:
        sampling = Sampling(steps=steps, guidance=2.0, track_guidance=None, noise=noise)
        return model.sample(z0, ["go"], sampling, generator=torch.Generator().manual_seed(5))

    assert torch.equal(sample(0.0), sample(None))
    assert torch.equal(sample(1.0), sample(1.0))
    assert not torch.allclose(sample(1.0), sample(0.0), atol=1e-3)
    assert not torch.allclose(sample(0.5), sample(1.0), atol=1e-3)
    head = model.head[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(torch.linspace(-1, 1, head.bias.numel()))
    fixed = z0[:, :, None] + head.bias.view(1, 1, 2, 4, 1, 1)  # (B, views, K, C, h, w): the residual per channel
    for noise in (0.0, 0.5, 1.0):
        torch.testing.assert_close(sample(noise), fixed, rtol=0, atol=1e-5)


def test_cell_attention_starts_as_the_conv_block_and_joins_the_views(tmp_path):
    """With attention_heads the model starts exactly as its convolutional part (zero output projections) and, once
    trained, one view's noisy chunk informs the other view's prediction, which the conv-only model (views as
    separate samples, seeing each other's first frame only) cannot do."""
    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    torch.manual_seed(0)
    conv = VideoModel(cfg)
    attn = VideoModel(replace(cfg, attention_heads=4))
    missing = attn.load_state_dict(conv.state_dict(), strict=False).missing_keys
    assert missing and all(".attention." in k for k in missing)
    x, z0 = torch.randn(2, 2, 2, 4, 8, 8), torch.randn(2, 2, 4, 8, 8)
    args = (torch.rand(2), z0, torch.randn(2, 16), torch.zeros(2))
    torch.testing.assert_close(attn(x, *args), conv(x, *args))
    for block in attn.blocks:  # as after training: non-zero output projections
        torch.nn.init.normal_(block.attention.attn.out_proj.weight, std=0.2)
    for name, model, joined in (("conv", conv, False), ("attention", attn, True)):
        x1 = x.clone().requires_grad_(True)
        model(x1, *args)[:, 1, :, :, 7, 7].sum().backward()  # the wrist view's far corner
        reach = float(x1.grad[:, 0, :, :, 0, 0].abs().sum())  # from the agentview's opposite corner
        assert (reach > 0) == joined, (name, reach)
    save_video_model(tmp_path / "old.pt", conv)
    blob = torch.load(tmp_path / "old.pt", weights_only=False)
    del blob["config"]["attention_heads"]  # a checkpoint saved before the field existed
    torch.save(blob, tmp_path / "old.pt")
    loaded, _ = load_video_model(tmp_path / "old.pt")
    assert loaded.cfg.attention_heads is None
    torch.testing.assert_close(loaded(x, *args), conv(x, *args))


class _Stop(Exception):
    pass


def _stop_at(step: int):
    """A tracker that interrupts training after `step` (its resume state is that of the last checkpoint)."""
    def track(s: int, _values: dict) -> None:
        if s == step:
            raise _Stop
    return track


def test_interrupted_v_and_video_model_trainings_end_with_the_uninterrupted_weights(tmp_path):
    """V and the video model checkpoint every 3 steps here; a training stopped after step 4 resumes from the
    state of step 3 and ends, after 8 steps, with exactly the weights of a run that was never stopped."""
    frames = np.random.default_rng(0).integers(0, 255, (16, 64, 64, 3), dtype=np.uint8)
    v_cfg = vision_cfg(channels=8, width=8)
    reference, _ = train_vision(frames, v_cfg, steps=8, batch=4, lr=1e-3, seed=3)
    state = tmp_path / "vision_state.pt"
    with pytest.raises(_Stop):
        train_vision(frames, v_cfg, steps=8, batch=4, lr=1e-3, seed=3, track=_stop_at(4), state_path=state,
                     checkpoint_every=3)
    assert torch.load(state, weights_only=False)["step"] == 3
    lines: list[str] = []
    resumed, losses = train_vision(frames, v_cfg, steps=8, batch=4, lr=1e-3, seed=3, log=lines.append,
                                   state_path=state, checkpoint_every=3)
    assert any("resumed from" in ln and "at step 3" in ln for ln in lines) and len(losses) == 8
    for (name, a), b in zip(reference.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name  # the latent statistics (drawn after training) included

    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    episodes = [LatentEpisode(torch.randn(6, 2, 4, 8, 8), "go")]

    def video_model() -> VideoModel:
        torch.manual_seed(1)
        return VideoModel(cfg)

    reference = video_model()
    train_video_model(reference, episodes, steps=8, batch=4, lr=1e-3, seed=3)
    state = tmp_path / "train_state.pt"
    with pytest.raises(_Stop):
        train_video_model(video_model(), episodes, steps=8, batch=4, lr=1e-3, seed=3, track=_stop_at(4),
                          state_path=state, checkpoint_every=3)
    resumed = video_model()
    assert len(train_video_model(resumed, episodes, steps=8, batch=4, lr=1e-3, seed=3, state_path=state,
                                 checkpoint_every=3)) == 8
    for (name, a), b in zip(reference.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_bf16_video_training_keeps_float32_weights_resumes_exactly_and_learns_what_float32_does(tmp_path):
    """`worldmodel.precision=bf16` runs the objective under bfloat16 autocast: the weights stay float32 and move
    away from float32 training's only by rounding (the two loss curves agree to a few percent), a stopped run
    resumes to the uninterrupted run's weights, and an unknown precision is refused."""
    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    episodes = [LatentEpisode(torch.randn(6, 2, 4, 8, 8, generator=torch.Generator().manual_seed(i)), "go")
                for i in range(3)]

    def video_model() -> VideoModel:
        torch.manual_seed(1)
        return VideoModel(cfg)

    fp32, bf16 = video_model(), video_model()
    loss32 = train_video_model(fp32, episodes, steps=30, batch=4, lr=3e-3, seed=3)
    loss16 = train_video_model(bf16, episodes, steps=30, batch=4, lr=3e-3, seed=3, precision="bf16")
    assert all(p.dtype == torch.float32 for p in bf16.parameters())
    assert loss16 != loss32 and not torch.equal(fp32.stem.weight, bf16.stem.weight)
    assert np.mean(loss16[-10:]) < 0.8 * np.mean(loss16[:5])  # it learns
    assert abs(np.mean(loss16[-10:]) - np.mean(loss32[-10:])) < 0.05 * np.mean(loss32[-10:])

    state = tmp_path / "train_state.pt"
    with pytest.raises(_Stop):
        train_video_model(video_model(), episodes, steps=30, batch=4, lr=3e-3, seed=3, track=_stop_at(10),
                          state_path=state, checkpoint_every=7, precision="bf16")
    resumed = video_model()
    train_video_model(resumed, episodes, steps=30, batch=4, lr=3e-3, seed=3, state_path=state, checkpoint_every=7,
                      precision="bf16")
    for (name, a), b in zip(bf16.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="autocast 'fp8' is not one of"):
        Optimisation(steps=1, lr=1e-3, schedule="one_cycle", warmup=0.1, clip=1.0, fused=False, autocast="fp8")


def test_motion_weights_put_the_moving_cell_on_a_par_with_the_static_ones():
    residual = torch.zeros(1, 2, 3, 4, 8, 8)
    residual[0, 0, 1, :, 2, 5] = 0.5  # one keyframe of one view: a single cell moves
    w = motion_weights(residual, 2.0)
    assert w.shape == (1, 2, 3, 1, 8, 8)
    assert w[0, 0, 1, 0, 2, 5] == pytest.approx(1 + 2.0 * 64, rel=1e-3)  # its change is 64x the keyframe's mean change
    w[0, 0, 1, 0, 2, 5] = 1.0
    assert torch.all(w == 1.0)  # static cells, and keyframes without motion, weigh 1


def test_a_play_share_of_the_fine_tuning_batch_comes_from_the_play_episodes():
    cfg = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
    model = VideoModel(cfg)
    demos = [LatentEpisode(torch.full((5, 2, 4, 8, 8), float(i)), f"demo {i}") for i in range(2)]
    play = [LatentEpisode(torch.full((5, 2, 4, 8, 8), 10.0 + i), f"play {i}") for i in range(3)]
    b = make_batch(demos, model, 16, np.random.default_rng(0), text_dropout=0.0, cond_noise=0.0, extra=play,
                   extra_share=0.25)
    z0, prompts = b.z0, b.prompts
    from_play = [p.startswith("play") for p in prompts]
    assert sum(from_play) == 4  # round(0.25 x 16)
    mask = torch.tensor(from_play)
    assert torch.all(z0[mask] >= 10) and torch.all(z0[~mask] < 2)  # each sample's frames are its episode's
    alone = make_batch(demos, model, 16, np.random.default_rng(0), text_dropout=0.0, cond_noise=0.0)
    assert alone.prompts[:12] == prompts[:12]  # the demo draws come first and are a batch's draws from the demos alone
    assert {p for p in alone.prompts} == {"demo 0", "demo 1"}


def test_fine_tuning_with_a_play_share_reads_the_bases_play_episodes_of_the_demos_scenes(smoke_synth, capsys):
    """worldmodel.finetune_play_share: fine-tuning mixes in the play episodes (of the base's own play stage) whose
    scene has a demo; a play suite with none of them is a config error before anything runs."""
    from dreamfoca.sim.tasks import ALL_TASKS

    outputs = smoke_synth
    play = "play.tasks=[play_reach_red,pre_object_stack_red_green,pre_object_push_red_front]"  # 1 episode each
    args = ["stage=finetune_video", "profile=smoke", play, "worldmodel.finetune_play_share=0.5"]
    assert main([*args, f"outputs={outputs}"]) == 0
    metrics = json.loads((stage_dir(args, "finetune_video", outputs) / "metrics.json").read_text())
    rows = [json.loads(line) for line in (stage_dir(args, "play", outputs) / "episodes.jsonl").read_text().splitlines()]
    in_scene = [r for r in rows if ALL_TASKS[r["task_name"]].scene == "object"]
    assert len(in_scene) == 2 and len(rows) == 3  # the object scene's two tasks, not the play scene's reach
    assert metrics["play_episodes"] == 2 and metrics["play_share"] == 0.5
    capsys.readouterr()
    assert main(["stage=finetune_video", "profile=smoke", "worldmodel.finetune_play_share=0.5",
                 f"outputs={outputs}"]) == 2
    assert "play.tasks=multitask" in capsys.readouterr().err  # smoke's play suite is the play scene's alone
    assert main([*args[:3], "worldmodel.finetune_play_share=1.5", f"outputs={outputs}"]) == 2
    assert "worldmodel.finetune_play_share=1.5 must be in (0, 1)" in capsys.readouterr().err
    # worldmodel.track_play: the same play episodes teach the track regressor alone
    tracked = [*args[:3], "worldmodel.track=true", "worldmodel.track_play=true"]
    assert main([*tracked, f"outputs={outputs}"]) == 0
    metrics = json.loads((stage_dir(tracked, "finetune_video", outputs) / "metrics.json").read_text())
    assert metrics["track_play"] is True and metrics["play_episodes"] == 2 and metrics["play_share"] == 0.0
    capsys.readouterr()
    assert main([*args[:3], "worldmodel.track_play=true", f"outputs={outputs}"]) == 2
    assert "worldmodel.track=None must be true when worldmodel.track_play is" in capsys.readouterr().err
    assert main(["stage=finetune_video", "profile=smoke", "worldmodel.track=true", "worldmodel.track_play=true",
                 f"outputs={outputs}"]) == 2
    assert "worldmodel.track_play=True must be null unless play.tasks" in capsys.readouterr().err


def test_compositing_keeps_the_real_first_frame_where_the_decoded_video_is_still():
    from dreamfoca.worldmodel.decoding import composite, decode_rollout

    first = torch.rand(3, 16, 16)
    decoded = torch.full((3, 3, 16, 16), 0.5)  # a blurred decoder: flat grey, the first frame's detail lost
    decoded[1:, :, 2:4, 2:4] = 0.9  # something moved into a 2x2 patch
    out = composite(decoded, first, threshold=0.3)
    torch.testing.assert_close(out[0], first)
    far = torch.ones(16, 16, dtype=torch.bool)
    far[1:5, 1:5] = False  # the patch and its one-pixel dilation
    torch.testing.assert_close(out[1][:, far], first[:, far])  # still pixels: the sharp real ones
    torch.testing.assert_close(out[1][:, 2:4, 2:4], decoded[1][:, 2:4, 2:4])  # moved pixels: the decoded ones
    half = composite(decoded, first, threshold=2.4)  # a change of 1.2 (0.4 x 3 channels) weighs 1/2
    torch.testing.assert_close(half[2][:, 3, 3], 0.5 * decoded[2][:, 3, 3] + 0.5 * first[:, 3, 3])
    vision = FrozenVision(vision_cfg())
    z = vision.encode(torch.rand(2, 3, 64, 64))
    torch.testing.assert_close(decode_rollout(vision, z, None, None), vision.decode(z))
    with pytest.raises(ValueError, match="real first frame"):
        decode_rollout(vision, z, None, 0.3)


def test_image_metrics_against_hand_values():
    a = torch.zeros(1, 3, 8, 8)
    b = torch.full((1, 3, 8, 8), 0.1)
    assert psnr(b, a) == pytest.approx(20.0, abs=1e-4)  # MSE 0.01
    assert ssim(a + 0.5, a + 0.5) == pytest.approx(1.0, abs=1e-6)
    mask = moving_mask(b, a, threshold=0.2)
    assert mask.sum() == 64 and mask.shape == (1, 1, 8, 8)
    assert np.isnan(psnr(b, a, mask & False))


def test_gripper_found_in_a_simulator_video_and_not_once_it_is_erased():
    """The gripper-presence metric on a video whose answer is known: the simulator's own frames keep the gripper
    wherever the real frame shows it (1.0); the same frames with the gripper's pixels (from the simulator's
    segmentation) painted over in the table's colour lose it everywhere (0.0)."""
    import mujoco

    from dreamfoca.data.grounder import gripper_centroids
    from dreamfoca.sim.experts import ScriptedExpert
    from dreamfoca.worldmodel.evaluation import gripper_agreement

    env = TabletopEnv("object_red_plate")
    env.reset(seed=3)
    grip_bodies = {mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, n) for n in
                   ("hand", "finger_left", "finger_right")}
    grip_geoms = [g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] in grip_bodies]
    agent = ScriptedExpert(env, 3)
    frames, erased = [], []
    for _ in range(60):
        frame = env.render_camera("agentview")
        seg = env.segment_camera("agentview")
        mask = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], grip_geoms)
        frames.append(frame)
        erased.append(np.where(mask[..., None], np.array([153, 128, 97], np.uint8), frame))
        env.advance(agent.act())
    env.close()
    real = gripper_centroids(np.stack(frames))
    same = gripper_agreement(real, real)
    shown = ~np.isnan(same["found"])
    assert shown.mean() > 0.9 and np.all(same["found"][shown] == 1) and np.all(same["located"][shown] == 1)
    gone = gripper_agreement(gripper_centroids(np.stack(erased)), real)
    assert np.array_equal(~np.isnan(gone["found"]), shown) and np.nansum(gone["found"]) == 0.0
    # a frozen first frame shows a gripper, but not where the moving one is once it has moved away
    frozen = gripper_agreement(gripper_centroids(np.repeat(np.stack(frames[:1]), len(frames), axis=0)), real)
    assert np.nanmean(frozen["found"]) == 1.0 and np.nanmean(frozen["located"]) < 0.7


def test_critic_reads_the_goal_from_real_final_frames():
    env = TabletopEnv("object_red_plate")
    ep = record_episode(env, seed=5)
    scene = SCENES["object"]
    critic = Critic(real_step_p99=1.0)
    last = ep.images["agentview"][-3:]
    assert critic.instruction_score(last, "put the red cube on the plate", scene) == 1.0
    assert critic.instruction_score(last, "put the blue cube on the plate", scene) == 0.0
    assert critic.instruction_score(ep.images["agentview"][:1], "put the red cube on the plate", scene) == 0.0
    assert critic.persistence(ep.images["agentview"][::4]) >= 0.9  # the gripper may briefly occlude a cube
    blank = ep.images["agentview"][::4].copy()
    blank[1:] = blank[1:, :1, :1]  # every object vanishes after the first frame
    assert critic.persistence(blank) < 0.2
    from dreamfoca.sim.tasks import SubGoal
    push = record_episode(TabletopEnv("goal_push_blue_front"), seed=5)
    goal = SubGoal("push", "blue_cube", "front")
    assert subgoal_visible_done(goal, push.images["agentview"][-1])
    assert not subgoal_visible_done(goal, push.images["agentview"][0])


def test_pretrain_finetune_synthesize_chain(smoke_synth):
    outputs = smoke_synth
    smoke = ["stage=synthesize", "profile=smoke"]
    pre, base, ft, syn = (stage_dir(smoke, s, outputs)
                          for s in ("pretrain", "pretrain_video", "finetune_video", "synthesize"))
    pm = json.loads((pre / "metrics.json").read_text())
    assert set(pm["vision_recon_psnr_heldout"]) == {"agentview", "wrist"}
    bm = json.loads((base / "metrics.json").read_text())
    assert bm["vision_hash"] == pm["vision_hash"] and bm["heldout_episodes"] == pm["heldout_episodes"] > 0
    assert np.isfinite(bm["val_loss"])
    # the models supersede the resume states
    assert not list(pre.glob("*state.pt")) + list(base.glob("*state.pt")) + list(ft.glob("*state.pt"))
    fm = json.loads((ft / "metrics.json").read_text())
    assert set(fm["heldout"]) == {"finetuned", "base", "copy_first_frame"}
    assert all(len(v["psnr_moving"]) == len(v["gripper_found"]) == 4 for v in fm["heldout"].values())
    for v in fm["heldout"].values():  # each view alone; both views' figure is their mean (every episode has both)
        assert len(v["psnr_moving_wrist"]) == 4
        for key in ("psnr", "ssim"):  # (a view without moving pixels leaves psnr_moving's mean to the other)
            assert np.allclose(v[key], (np.array(v[f"{key}_agentview"]) + v[f"{key}_wrist"]) / 2, atol=1e-3)
    assert all(0.0 <= v["gripper_located_share"] <= v["gripper_found_share"] <= 1.0 for v in fm["heldout"].values())
    assert fm["swap_test"]["finetuned"]["pairs"] == fm["heldout_episodes"]  # every target scene has 2+ tasks
    assert 0.0 <= fm["swap_test"]["finetuned"]["own_instruction_score"] <= 1.0
    stats = json.loads((syn / "synth_stats.json").read_text())
    records = [json.loads(line) for line in (syn / "all_rollouts.jsonl").read_text().splitlines()]
    assert stats["rollouts"] == len(records) == len({r["id"] for r in records})
    assert stats["variation_rollouts"] > 0
    kept = [json.loads(line) for line in (syn / "episodes.jsonl").read_text().splitlines()]
    assert len(kept) == stats["kept"] == sum(r["kept"] for r in records)
    for r in kept:
        assert {"source_episode", "prompt", "video_model_hash", "seed", "critic"} <= set(r)
    if kept:
        ds = open_dataset(syn / "dataset", required=["observation.roi.agentview", "observation.images.wrist"])
        assert "action" not in ds.features and "observation.state" not in ds.features
        assert ds.num_episodes == len(kept) and ds.fps == 5
    assert (syn / "contact_sheet.png").exists() and len(list((syn / "previews").glob("*.mp4"))) == 2
    # bench/chain_time.py: the chain's own done.json seconds and their sum; a chain not built is named
    script, names = REPO / "bench" / "chain_time.py", "pretrain,pretrain_video,finetune_video,synthesize"
    out = outputs.parent / "chain.json"
    subprocess.run([sys.executable, str(script), "--outputs", str(outputs), "--profile", "smoke", "--stages", names,
                    "--out", str(out)], check=True, capture_output=True)
    chain = json.loads(out.read_text())
    recorded = {d.parent.name: json.loads((d / "done.json").read_text())["seconds"] for d in (pre, base, ft, syn)}
    assert {n: r["seconds"] for n, r in chain["stages"].items()} == recorded
    assert chain["stages"]["synthesize"]["dir"] == str(syn.relative_to(outputs))
    assert chain["total_seconds"] == round(sum(recorded.values()), 1) > 0
    other = subprocess.run([sys.executable, str(script), "--outputs", str(outputs), "--profile", "smoke",
                            "--stages", names, "--out", str(out), "synth.rollouts_per_episode=7"],
                           capture_output=True, text=True)
    assert other.returncode != 0 and other.stderr.strip().splitlines()[-1].startswith("not built yet: ")


def test_video_quality_on_more_heldout_episodes_and_two_models_paired(smoke_synth):
    """bench/video_quality.py with twice the stage's held-out episodes scores the stage's own first, exactly as
    the stage did; bench/video_paired.py of a result against itself is 0, and of its fine-tuned model against its
    base the result's own paired difference."""
    outputs = smoke_synth
    fm = json.loads((stage_dir(["stage=finetune_video", "profile=smoke"], "finetune_video", outputs)
                     / "metrics.json").read_text())
    n = fm["heldout_episodes"]
    for v in fm["heldout"].values():
        per = v["gripper_located_per_episode"]
        assert len(per) == n and all(x is None or 0.0 <= x <= 1.0 for x in per)
    vq, paired = outputs.parent / "vq.json", outputs.parent / "paired.json"
    bench = REPO / "bench"
    subprocess.run([sys.executable, str(bench / "video_quality.py"), "--outputs", str(outputs), "--profile", "smoke",
                    "--regime", "100", "--heldout-per-task", "2", "--out", str(vq)], check=True, capture_output=True)
    q = json.loads(vq.read_text())
    assert len(q["episode_ids"]) == 2 * n and len({tuple(i) for i in q["episode_ids"]}) == 2 * n
    assert len({task for task, _ in q["episode_ids"]}) == n  # smoke: one stage episode per task
    for model in ("finetuned", "base", "copy_first_frame"):
        assert q["gripper_located_per_episode"][model][:n] == fm["heldout"][model]["gripper_located_per_episode"]
    assert q["located_vs_base"]["tasks"] == n and q["sampling"]["the_stage's_own"] is False
    # a sampling setting the stage was not run with reaches the sampler: stochastic steps move the fine-tuned
    # model's figures, never the copy-first-frame row's
    noisy = outputs.parent / "vq_noise.json"
    subprocess.run([sys.executable, str(bench / "video_quality.py"), "--outputs", str(outputs), "--profile", "smoke",
                    "--regime", "100", "--sample-noise", "1", "--out", str(noisy)], check=True, capture_output=True)
    nq = json.loads(noisy.read_text())
    assert nq["sampling"]["noise"] == 1.0 and nq["sampling"]["the_stage's_own"] is False
    assert nq["heldout"]["copy_first_frame"]["psnr"] == fm["heldout"]["copy_first_frame"]["psnr"]
    assert nq["heldout"]["finetuned"]["psnr"] != fm["heldout"]["finetuned"]["psnr"]

    def compare(*args: str) -> dict:
        subprocess.run([sys.executable, str(bench / "video_paired.py"), *args, "--out", str(paired)], check=True,
                       capture_output=True)
        return json.loads(paired.read_text())

    same = compare(str(vq), str(vq))
    assert same["diff"] == 0.0 and same["ci95"] == [0.0, 0.0] and same["verdict"] == "not separated"
    assert compare(str(vq), str(vq), "--model-b", "base")["diff"] == q["located_vs_base"]["diff"]
    missing = subprocess.run([sys.executable, str(bench / "video_paired.py"), str(vq), str(outputs / "nope.json"),
                              "--out", str(paired)], capture_output=True, text=True)
    assert missing.returncode != 0 and missing.stderr.strip().startswith("error: no result file")


def test_a_motion_weighted_base_is_another_base_on_the_same_v(smoke_synth):
    """worldmodel.base_motion_weight re-keys (and retrains) the base video model only, with the weighted loss."""
    from dreamfoca.artifacts import Pretrain, PretrainVideo

    outputs = smoke_synth
    args = ["stage=pretrain_video", "profile=smoke", "worldmodel.base_motion_weight=3"]
    assert main([*args, f"outputs={outputs}"]) == 0
    video, plain = stage_dir(args, "pretrain_video", outputs), stage_dir(args[:2], "pretrain_video", outputs)
    assert video != plain and stage_dir(args, "pretrain", outputs) == stage_dir(args[:2], "pretrain", outputs)
    v = Pretrain(stage_dir(args, "pretrain", outputs)).vision_hash
    weighted, unweighted = PretrainVideo(video).load(v), PretrainVideo(plain).load(v)
    assert weighted.cfg == unweighted.cfg
    diff = [(a - b).abs().max().item() for a, b in zip(weighted.parameters(), unweighted.parameters(), strict=True)]
    assert max(diff) > 1e-4  # the same init and batches, another loss


def test_grounded_base_pretrains_on_play_maps_and_fine_tunes_without_new_channels(smoke_synth, capsys):
    """worldmodel.base_grounding=true: the base reads grounding maps from pretraining on, and fine-tuning keeps
    its weights for them instead of adding zero-initialised ones."""
    from dreamfoca.artifacts import Pretrain, PretrainVideo
    from dreamfoca.worldmodel.checkpoint import load_video_model
    from dreamfoca.worldmodel.grounding import CHANNELS

    outputs = smoke_synth
    args = ["stage=finetune_video", "profile=smoke", "worldmodel.base_grounding=true"]
    assert main([*args, f"outputs={outputs}"]) == 0
    pre, video, ft = (stage_dir(args, s, outputs) for s in ("pretrain", "pretrain_video", "finetune_video"))
    assert video != stage_dir(args[:2], "pretrain_video", outputs)  # its own base, beside the default one
    assert pre == stage_dir(args[:2], "pretrain", outputs)  # on the same V
    base = PretrainVideo(video).load(Pretrain(pre).vision_hash)
    assert base.cfg.grounding_channels == CHANNELS
    c = base.cfg.latent_channels
    assert base.stem.weight[:, 2 * c: 2 * c + 2 * CHANNELS].abs().sum() > 0  # pretraining learned to read them
    tuned, _ = load_video_model(ft / "video.pt")
    assert tuned.cfg.grounding_channels == CHANNELS and tuned.stem.weight.shape == base.stem.weight.shape
    assert main([*args, "worldmodel.grounding=false", f"outputs={outputs}"]) == 2
    assert "worldmodel.grounding" in capsys.readouterr().err


def test_a_tracked_video_model_fine_tunes_and_synthesizes_on_the_same_base(smoke_synth, capsys):
    """worldmodel.track=true: fine-tuning adds the gripper-track regressor to the same base, records the track's
    own held-out figure, and synthesize rolls it out from the demos' first gripper centroids."""
    from dreamfoca.artifacts import Demos, Pretrain, PretrainVideo
    from dreamfoca.data.frames import episode_slices, load_video_frames
    from dreamfoca.data.grounder import gripper_centroids
    from dreamfoca.worldmodel.data import dataset_identity

    outputs = smoke_synth
    args = ["stage=synthesize", "profile=smoke", "worldmodel.track=true"]
    assert main([*args, f"outputs={outputs}"]) == 0
    ft = stage_dir(args, "finetune_video", outputs)
    assert ft != stage_dir(args[:2], "finetune_video", outputs)
    assert stage_dir(args, "pretrain_video", outputs) == stage_dir(args[:2], "pretrain_video", outputs)
    tuned, _ = load_video_model(ft / "video.pt")
    base = PretrainVideo(stage_dir(args, "pretrain_video", outputs)).load(
        Pretrain(stage_dir(args, "pretrain", outputs)).vision_hash)
    assert tuned.cfg.track and tuned.track is not None and not base.cfg.track
    metrics = json.loads((ft / "metrics.json").read_text())
    assert metrics["track"] is True and 0.0 <= metrics["heldout_track_located"] <= 1.0
    assert metrics["heldout"]["finetuned"]["gripper_located_share"] is not None
    dataset = Demos(stage_dir(args, "demos", outputs)).dataset
    cache = outputs / "_cache" / "features" / f"gripper_{dataset_identity(dataset)}.pt"  # computed once
    ds = open_dataset(dataset, check_videos=False)
    first = episode_slices(ds)[0]
    cached = torch.load(cache)[0]
    assert len(cached) == first.stop - first.start
    frames = load_video_frames(ds, "observation.images.agentview")[first][:3]
    np.testing.assert_array_equal(cached[:3].numpy(), gripper_centroids(frames))
    stats = json.loads((stage_dir(args, "synthesize", outputs) / "synth_stats.json").read_text())
    assert stats["rollouts"] > 0
    # a sampling key alone (track guidance 1 samples exactly as none): the weights are taken, measured anew
    again = ["stage=finetune_video", *args[1:], "worldmodel.track_guidance=1.0"]
    assert main([*again, f"outputs={outputs}"]) == 0
    ft1 = stage_dir(again, "finetune_video", outputs)
    assert ft1 != ft and f"taking the weights of {ft}" in (ft1 / "log.txt").read_text()
    assert "finetune video (full) step 0" in (ft / "log.txt").read_text()
    assert "finetune video (full) step" not in (ft1 / "log.txt").read_text()  # no training
    assert json.loads((ft1 / "metrics.json").read_text()) == metrics
    assert json.loads((ft1 / "training.json").read_text()) == json.loads((ft / "training.json").read_text())
    records = [json.loads((d / "done.json").read_text()) for d in (ft, ft1)]
    assert records[0]["training_hash"] == records[1]["training_hash"] and records[0]["hash"] != records[1]["hash"]
    capsys.readouterr()
    assert main([*args[:2], "worldmodel.track=sometimes", f"outputs={outputs}"]) == 2  # (YAML reads yes as true)
    assert "worldmodel.track='sometimes' must be true, false or null" in capsys.readouterr().err


def test_a_hand_track_fine_tunes_synthesizes_and_reports_its_height_error(smoke_synth):
    """worldmodel.track_hand=true: the track carries the demos' recorded hand states beside the centroids, the
    stage records the regressor's held-out hand-height error, and synthesize starts each rollout's track from its
    source demo's first state. With worldmodel.track_motion=true the regressor reads the described motion: the
    demos' from their annotations, the held-out episodes' and the synthesis jobs' from their sections; with
    worldmodel.track_hand_delta=true the video model reads the hand states as changes from each chunk's start, and
    with worldmodel.track_motion_dropout the variations' rollouts are told their source demo's style alone. Each
    rollout keeps the hand path it was planned along; a model without a hand track keeps none."""
    from dreamfoca.artifacts import ArtifactError, Demos, Synthetic
    from dreamfoca.worldmodel.data import episode_tracks, first_states, state_action_columns

    outputs = smoke_synth
    args = ["stage=synthesize", "profile=smoke", "worldmodel.track=true", "worldmodel.track_hand=true",
            "worldmodel.track_motion=true", "worldmodel.track_hand_delta=true", "worldmodel.track_motion_dropout=0.3"]
    assert main([*args, f"outputs={outputs}"]) == 0
    ft = stage_dir(args, "finetune_video", outputs)
    assert ft != stage_dir(args[:4], "finetune_video", outputs) != stage_dir(args[:3], "finetune_video", outputs)
    tuned, _ = load_video_model(ft / "video.pt")
    assert tuned.cfg.track and tuned.cfg.hand and tuned.hand is not None and tuned.cfg.motion and tuned.cfg.hand_delta
    assert tuned.cfg.motion_dropout == 0.3
    metrics = json.loads((ft / "metrics.json").read_text())
    assert 0.0 <= metrics["heldout_track_hand_height_error_cm"] < 30.0
    dataset = Demos(stage_dir(args, "demos", outputs)).dataset
    tracks, (states, _) = episode_tracks(dataset, outputs / "_cache" / "features", True), state_action_columns(dataset)
    assert tracks[0].shape == (len(states[0]), 6)
    np.testing.assert_allclose(tracks[0][:, 2:].numpy(), states[0] * HAND_SCALE, rtol=1e-6)
    np.testing.assert_array_equal(first_states(dataset, [1])[1], states[1][0])
    syn = stage_dir(args, "synthesize", outputs)
    stats = json.loads((syn / "synth_stats.json").read_text())
    assert stats["rollouts"] > 0 and stats["video_model_hash"] == metrics["model_hash"]
    # every rollout caches the hand path its track regressor planned, from its source demo's first state
    starts = first_states(dataset, list(range(len(states))))
    for r in map(json.loads, (syn / "all_rollouts.jsonl").read_text().splitlines()):
        with np.load(syn / "rollouts" / f"{r['id']}.npz") as z:
            assert z["hand_path"].shape == (len(z["img_agentview"]), 4)
            np.testing.assert_allclose(z["hand_path"][0], starts[r["source_episode"]], atol=1e-6)
    # a video model without a hand track plans none: its videos carry no hand path
    plain = Synthetic(stage_dir(["stage=synthesize", "profile=smoke"], "synthesize", outputs))
    with pytest.raises(ArtifactError, match="carry no hand path"):
        plain.hand_paths()
    for path in sorted((plain.root / "rollouts").glob("*.npz"))[:3]:
        with np.load(path) as z:
            assert "hand_path" not in z.files


def test_dataset_without_images_is_a_clear_error(tmp_path):
    from dreamfoca.worldmodel.data import encoded_dataset

    root = tmp_path / "noimages"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"features": {"observation.state": {"dtype": "float32"}},
                                                         "total_frames": 0}))
    with pytest.raises(DatasetError, match="lacks features.*observation.images.agentview"):
        encoded_dataset(root, FrozenVision(vision_cfg()), "x", tmp_path / "cache")


def test_corrupt_video_checkpoint_is_a_clear_error(smoke_synth, capsys):
    outputs = smoke_synth
    ft = stage_dir(["stage=synthesize", "profile=smoke"], "finetune_video", outputs)
    ckpt = ft / "video.pt"
    original = ckpt.read_bytes()
    try:
        ckpt.write_bytes(original[: len(original) // 2])
        assert main(["stage=synthesize", "profile=smoke", f"outputs={outputs}", "force=true",
                     "synth.rollouts_per_episode=1"]) == 2
        assert "video.pt is corrupt" in capsys.readouterr().err
    finally:
        ckpt.write_bytes(original)


def test_interrupted_synthesize_resumes_without_duplicates(smoke_synth, tmp_path):
    outputs = smoke_synth
    args = [sys.executable, str(REPO / "runner.py"), "stage=synthesize", "profile=smoke", f"outputs={outputs}",
            "synth.rollouts_per_episode=2", "synth.batch=4"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=(tmp_path / "a.log").open("w"), stderr=subprocess.STDOUT)
    stage_dirs = set((outputs / "synthesize").iterdir())
    deadline = time.time() + 240
    target = None
    while time.time() < deadline and proc.poll() is None:
        new = set((outputs / "synthesize").iterdir()) - stage_dirs
        if new:
            target = next(iter(new))
            if len(list((target / "rollouts").glob("*.npz"))) >= 4:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "finished before it could be interrupted"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert target is not None and not (target / "done.json").exists()
    done_before = {p.name for p in (target / "rollouts").glob("*.npz")}
    assert main(["stage=synthesize", "profile=smoke", f"outputs={outputs}", "synth.rollouts_per_episode=2",
                 "synth.batch=4"]) == 0
    records = [json.loads(line) for line in (target / "all_rollouts.jsonl").read_text().splitlines()]
    ids = [r["id"] for r in records]
    assert len(ids) == len(set(ids)) == len(list((target / "rollouts").glob("*.npz")))
    assert done_before <= {f"{i}.npz" for i in ids}
    assert not list((target / "rollouts").glob(".*tmp*"))
    kept = [json.loads(line) for line in (target / "episodes.jsonl").read_text().splitlines()]
    if kept:
        assert open_dataset(target / "dataset").num_episodes == len(kept)


def test_a_resumed_synthesize_gives_the_videos_of_an_uninterrupted_run(smoke_synth, tmp_path):
    """Every other rollout of a finished smoke synthesis removed (and done.json): the rerun regenerates the
    partly cached batches whole (a batch shares one noise generator) and every critic score is as before."""
    outputs = tmp_path / "outputs"
    shutil.copytree(smoke_synth, outputs, ignore=shutil.ignore_patterns("_locks"))
    args = ["stage=synthesize", "profile=smoke", f"outputs={outputs}"]
    assert main(args) == 0  # done already, unless another test changed the session's tree
    target = stage_dir(args, "synthesize", outputs)
    before = {r["id"]: r["critic"] for r in map(json.loads, (target / "all_rollouts.jsonl").read_text().splitlines())}
    removed = sorted(target.glob("rollouts/*.npz"))[::2]
    assert len(removed) >= 2
    for p in [*removed, target / "done.json"]:
        p.unlink()
    assert main(args) == 0
    after = {r["id"]: r["critic"] for r in map(json.loads, (target / "all_rollouts.jsonl").read_text().splitlines())}
    assert after == before


@pytest.mark.parametrize("task", ["novel_goal_push_red_back", "novel_spatial_stack_left_right"])
def test_critic_reads_a_push_to_the_back_and_a_stack_of_identical_cubes(task):
    """The expert's own episodes of the two goal kinds the target suite lacks: judged done at the end, not at the
    start, over several seeds (the yellow tower is one tall detection or two aligned ones)."""
    from dreamfoca.sim.tasks import ALL_TASKS

    t = ALL_TASKS[task]
    critic = Critic(real_step_p99=1.0)
    ends = []
    for seed in range(4):
        ep = record_episode(TabletopEnv(task), seed=seed)
        assert ep.success
        frames = ep.images["agentview"]
        assert critic.instruction_score(frames[:1], t.instruction, SCENES[t.scene]) == 0.0
        ends.append(critic.instruction_score(frames[-2:], t.instruction, SCENES[t.scene]))
    assert np.mean(ends) >= 0.75, ends
