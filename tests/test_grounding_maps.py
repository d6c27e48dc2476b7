"""Instruction grounding maps for the video model: where they point, and that the model can act on them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from _configs import video_cfg

from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.sim.instructions import InstructionError
from dreamfoca.sim.regions import project_points
from dreamfoca.sim.tasks import ALL_TASKS, SCENES, TARGET_TASKS
from dreamfoca.worldmodel.checkpoint import load_video_model, save_video_model
from dreamfoca.worldmodel.grounding import CHANNELS, box_coverage, goal_maps, instruction_maps, region_box
from dreamfoca.worldmodel.model import Sampling, VideoModel, with_grounding
from dreamfoca.worldmodel.train import LatentEpisode, make_batch, rollout, train_video_model

TINY = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)


def test_box_coverage_hand_computed():
    cover = box_coverage(np.array([0.125, 0.0, 0.3125, 0.25]), 4)  # cells are 0.25 wide
    expected = np.zeros((4, 4), np.float32)
    expected[0, 0], expected[0, 1] = 0.5, 0.25
    np.testing.assert_allclose(cover, expected, atol=1e-6)
    assert box_coverage(np.zeros(4), 8).sum() == 0  # the grounder's "not visible" box


def _first_frames(task: str, seed: int):
    env = TabletopEnv(task)
    env.reset(seed=seed)
    frames = {c: env.render_camera(c) for c in CAMERAS}
    return env, frames


def _cell_of(env: TabletopEnv, body: str, grid: int) -> tuple[int, int]:
    uv, _ = project_points(env.model, env.data, "agentview", env.body_pos(body)[None], 64, 64)
    return int(uv[0, 1] * grid), int(uv[0, 0] * grid)


def test_maps_mark_the_instructions_object_and_target_in_the_first_frame():
    task = TARGET_TASKS["object_red_plate"]
    env, frames = _first_frames(task.name, seed=7)
    scene = SCENES[task.scene]
    maps = instruction_maps(frames, task.instruction, scene, grid=8)
    assert maps.shape == (2, CHANNELS, 8, 8)
    agent = maps[0].numpy()
    # the object channel peaks where the simulator puts the red cube, the target channel at the plate
    assert np.unravel_index(agent[0].argmax(), (8, 8)) == _cell_of(env, "red_cube", 8)
    assert agent[1][_cell_of(env, "plate", 8)] > 0.5
    assert agent[2:].sum() == 0  # one sub-goal: the second pair is empty
    green = instruction_maps(frames, "put the green cube on the plate", scene, grid=8)[0].numpy()
    assert np.unravel_index(green[0].argmax(), (8, 8)) == _cell_of(env, "green_cube", 8)
    np.testing.assert_allclose(green[1], agent[1])  # same target, other object
    with pytest.raises(InstructionError, match="no purple cube"):
        instruction_maps(frames, "put the purple cube on the plate", scene, grid=8)
    env.close()


def test_play_primitives_get_maps_from_their_declared_subgoals():
    """The base video model's maps (worldmodel.base_grounding): a reach marks only its cube, a place-at marks its
    cube and, in the agentview only, the table region; a target task's declared sub-goals give its instruction's
    maps."""
    env, frames = _first_frames("play_reach_red", seed=3)
    reach = goal_maps(frames, ALL_TASKS["play_reach_red"].subgoals, grid=8).numpy()
    assert np.unravel_index(reach[0, 0].argmax(), (8, 8)) == _cell_of(env, "red_cube", 8)
    assert reach[:, 1:].sum() == 0  # no target, no second sub-goal
    env.close()
    env, frames = _first_frames("play_place_red_back", seed=3)
    place = goal_maps(frames, ALL_TASKS["play_place_red_back"].subgoals, grid=8).numpy()
    assert place[0, 0][_cell_of(env, "red_cube", 8)] > 0.2 and place[0, 0].sum() < 2  # the cube's box, small
    np.testing.assert_allclose(place[0, 1], box_coverage(np.array(region_box("back")), 8))
    assert place[0, 1].sum() > 1.0 and place[1, 1].sum() == 0  # the wrist camera sees no fixed region
    env.close()
    task = TARGET_TASKS["long_red_plate_green_basket"]
    env, frames = _first_frames(task.name, seed=4)
    torch.testing.assert_close(goal_maps(frames, task.subgoals, 8),
                               instruction_maps(frames, task.instruction, SCENES[task.scene], 8))
    env.close()


def test_with_grounding_starts_exactly_at_the_base_model(tmp_path):
    torch.manual_seed(0)
    base = VideoModel(TINY)
    for block in base.blocks:  # non-zero residual branches, so the comparison means something
        torch.nn.init.normal_(block.conv2.weight, std=0.1)
    grounded = with_grounding(base, CHANNELS)
    x, z0 = torch.randn(3, 2, 2, 4, 8, 8), torch.randn(3, 2, 4, 8, 8)
    tau, sigma, text = torch.rand(3), torch.zeros(3), torch.randn(3, 16)
    maps = torch.rand(3, 2, CHANNELS, 8, 8)
    torch.testing.assert_close(grounded(x, tau, z0, text, sigma, maps), base(x, tau, z0, text, sigma))
    lora = with_grounding(base, CHANNELS)  # the LoRA fine-tuning variant: grounding first, then adapters
    lora.add_lora(2)
    lora.cfg = replace(lora.cfg, lora_rank=2)
    save_video_model(tmp_path / "video.pt", lora)
    loaded, _ = load_video_model(tmp_path / "video.pt")
    torch.testing.assert_close(loaded(x, tau, z0, text, sigma, maps), base(x, tau, z0, text, sigma))
    assert loaded.cfg.grounding_channels == CHANNELS and loaded.cfg.lora_rank == 2
    with pytest.raises(ValueError, match="already reads"):
        with_grounding(grounded, CHANNELS)
    with pytest.raises(ValueError, match="pass rollout"):
        rollout(grounded, z0[:1], ["go"], keyframes=2, sampling=Sampling.euler(2))


def test_make_batch_drops_grounding_with_the_text():
    model = VideoModel(replace(TINY, grounding_channels=CHANNELS))
    ep = LatentEpisode(torch.randn(5, 2, 4, 8, 8), "go", torch.ones(2, CHANNELS, 8, 8))
    rng = np.random.default_rng(0)
    b = make_batch([ep], model, 64, rng, text_dropout=0.5)
    prompts, maps = b.prompts, b.grounding
    dropped = torch.tensor([p is None for p in prompts])
    assert 0 < dropped.sum() < 64
    assert (maps[dropped] == 0).all() and (maps[~dropped] == 1).all()
    with pytest.raises(ValueError, match="some episodes have none"):
        make_batch([LatentEpisode(ep.latents, "go")], model, 4, rng)


def test_fine_tuning_learns_to_follow_the_grounding_maps():
    """Same first frame, same prompt, two marked objects: only the maps say which one moves."""
    torch.manual_seed(0)
    base = VideoModel(TINY)
    train_video_model(base, [LatentEpisode(torch.zeros(3, 2, 4, 8, 8), "move it")], steps=20, batch=8, lr=1e-3,
                      seed=0, desc="base")
    model = with_grounding(base, CHANNELS)
    z0 = torch.zeros(2, 4, 8, 8)
    episodes, futures = [], {}
    for name, (row, col) in {"top_left": (1, 1), "bottom_right": (6, 6)}.items():
        maps = torch.zeros(2, CHANNELS, 8, 8)
        maps[:, 0, row, col] = 1.0
        step = torch.zeros(2, 4, 8, 8)
        step[:, :, row, col] = 1.0  # the marked cell changes, nothing else
        futures[name] = (maps, step)
        episodes.append(LatentEpisode(torch.stack([z0, z0 + step, z0 + 2 * step]), "move it", maps))
    train_video_model(model, episodes, steps=400, batch=16, lr=3e-3, seed=0, desc="grounded")
    for name, (maps, step) in futures.items():
        out = rollout(model, z0[None], ["move it"], keyframes=1, sampling=Sampling.euler(10), seed=1,
                      grounding=maps[None])[0]
        other = [s for k, (_, s) in futures.items() if k != name][0]
        err = (out[:, 1] - step).abs().sum()
        assert err < 0.25 * step.abs().sum(), (name, float(err))
        assert (out[:, 1] - other).abs().sum() > 4 * err  # the maps, not the text, decide which cell moves
