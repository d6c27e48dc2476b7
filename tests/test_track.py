"""The gripper track: its maps, the regressor added to a base video model, and a video model that draws the
gripper where the track puts it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from _configs import video_cfg

from dreamfoca.worldmodel.checkpoint import load_video_model, save_video_model
from dreamfoca.worldmodel.evaluation import track_hand_height_error, track_located
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import Sampling, VideoModel, with_grounding, with_track
from dreamfoca.worldmodel.track import (
    HAND_SCALE,
    hand_features,
    motion_features,
    track_dims,
    track_loss,
    track_maps,
)
from dreamfoca.worldmodel.train import LatentEpisode, flow_loss, make_batch, rollout, train_video_model, video_objective

TINY = video_cfg(latent_channels=4, keyframes=2, stride=1, hidden=32, blocks=2, text_dim=16, cond_dim=32)
ROW, START = 4, 4  # the "gripper" cell of the toy episodes starts at (row 4, column 4) of the 8x8 grid


def centre(col: int, row: int = ROW) -> list[float]:
    return [(col + 0.5) / 8, (row + 0.5) / 8]


def toy_episode(cols: list[int], prompt: str) -> LatentEpisode:
    """A "gripper" (channel 0 = 1 in one cell) that visits `cols` of row ROW, with its centroids."""
    frames = torch.zeros(len(cols), 2, 4, 8, 8)
    for t, col in enumerate(cols):
        frames[t, :, 0, ROW, col] = 1.0
    return LatentEpisode(frames, prompt, None, torch.tensor([centre(c) for c in cols]))


def drawn_column(latents: torch.Tensor) -> list[int]:
    """The column of the brightest channel-0 cell of row ROW in the agentview of each keyframe (K, 2, C, h, w)."""
    return latents[:, 0, 0, ROW].argmax(dim=-1).tolist()


def test_track_maps_peak_at_the_centroid_and_are_empty_where_the_gripper_is_unseen():
    points = torch.tensor([[[0.3, 0.7], [float("nan"), float("nan")]]])
    maps = track_maps(points, 8)
    assert maps.shape == (1, 2, 8, 8)
    row, col = divmod(int(maps[0, 0].argmax()), 8)
    assert (row, col) == (5, 2)  # v = 0.7 -> row 5, u = 0.3 -> column 2
    assert maps[0, 0].max() > 0.8 and maps[0, 0, 0, 7] < 1e-3
    assert torch.all(maps[0, 1] == 0)
    pred, real = torch.zeros(2, 2, 2), torch.tensor([[[0.1, 0.1], [float("nan"), 0.0]], [[0.3, 0.4], [0.0, 0.0]]])
    keep = torch.tensor([True, False])
    assert float(track_loss(pred, real, keep)) == pytest.approx(0.02)  # one seen keyframe of the kept sample
    assert float(track_loss(pred, real, torch.tensor([False, False]))) == 0.0


def test_with_track_starts_exactly_at_the_base_model(tmp_path):
    torch.manual_seed(0)
    base = with_grounding(VideoModel(TINY), CHANNELS)
    for block in base.blocks:  # non-zero residual branches, so the comparison means something
        torch.nn.init.normal_(block.conv2.weight, std=0.1)
    tracked = with_track(base)
    assert tracked.cfg.track and tracked.track is not None and base.track is None
    x, z0 = torch.randn(3, 2, 2, 4, 8, 8), torch.randn(3, 2, 4, 8, 8)
    tau, sigma, text = torch.rand(3), torch.zeros(3), torch.randn(3, 16)
    maps, points = torch.rand(3, 2, CHANNELS, 8, 8), torch.rand(3, 2, 2)
    torch.testing.assert_close(tracked(x, tau, z0, text, sigma, maps, points), base(x, tau, z0, text, sigma, maps))
    save_video_model(tmp_path / "video.pt", tracked)
    loaded, _ = load_video_model(tmp_path / "video.pt")
    torch.testing.assert_close(loaded(x, tau, z0, text, sigma, maps, points), tracked(x, tau, z0, text, sigma, maps,
                                                                                        points))
    elapsed = torch.tensor([0.0, 4.0, 30.0])
    torch.testing.assert_close(loaded.predict_track(z0, text, maps, points[:, 0], elapsed),
                               tracked.predict_track(z0, text, maps, points[:, 0], elapsed))
    lora = with_track(base)  # the LoRA variant: the base's convs frozen behind adapters, the new regressor trained
    lora.add_lora(2)
    trainable = {n.split(".")[0] for n, p in lora.named_parameters() if p.requires_grad}
    assert "track" in trainable and all(p.requires_grad for p in lora.track.parameters())
    assert not any(type(m).__name__ == "LoRAConv2d" for m in lora.track.modules())
    with pytest.raises(ValueError, match="already follows"):
        with_track(tracked)
    with pytest.raises(ValueError, match="before the gripper track"):
        with_grounding(with_track(VideoModel(TINY)), CHANNELS)
    with pytest.raises(ValueError, match="pass rollout"):
        rollout(tracked, z0[:1], ["go"], keyframes=2, sampling=Sampling.euler(2), grounding=maps[:1])
    with pytest.raises(ValueError, match="no gripper centroids"):
        make_batch([LatentEpisode(torch.zeros(3, 2, 4, 8, 8), "go", maps[0])], tracked, 4, np.random.default_rng(0))


def test_the_video_model_draws_the_gripper_where_the_track_puts_it():
    """One prompt, one first frame, two paths: only the track says which way the gripper goes."""
    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=1)))
    paths = {"left": [4, 3, 2, 1, 0], "right": [4, 5, 6, 7, 7]}
    episodes = [toy_episode(cols, "move it") for cols in paths.values()]
    batch = make_batch(episodes, model, 8, np.random.default_rng(0))
    assert batch.gripper.shape == (8, 2) and batch.track.shape == (8, 2, 2) and batch.first.shape == (8, 2, 4, 8, 8)
    torch.testing.assert_close(batch.first, torch.stack([episodes[0].latents[0]] * 8))  # the same first frame
    assert batch.elapsed.min() >= 0 and batch.elapsed.max() <= 4
    train_video_model(model, episodes, steps=400, batch=16, lr=3e-3, seed=0, desc="tracked")
    z0 = episodes[0].latents[:1]
    for cols in paths.values():
        track = torch.tensor([[centre(c) for c in cols[1:3]]])
        out = model.sample(z0, ["move it"], Sampling.euler(10), generator=torch.Generator().manual_seed(1),
                           track=track)[0]
        assert drawn_column(out.transpose(0, 1)) == cols[1:3]
        # a given (recorded) track replaces the regressor's in a rollout, chunk after chunk
        given = torch.tensor([[centre(c) for c in cols[1:]]])
        out = rollout(model, z0, ["move it"], keyframes=4, sampling=Sampling.euler(10), seed=1, given_track=given)[0]
        assert drawn_column(out.transpose(0, 1)[1:]) == cols[1:]
    with pytest.raises(ValueError, match=">= 4 keyframes"):
        rollout(model, z0, ["move it"], keyframes=4, sampling=Sampling.euler(2), given_track=given[:, :3])


def test_a_tracked_model_predicts_the_track_and_chains_it_over_chunks():
    """Two prompts, one first frame: the regressor learns which way each goes, and a two-chunk rollout draws the
    gripper on the real path, the second chunk's track starting where the first one's ended."""
    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=2)))
    paths = {"go left": [4, 3, 2, 1, 0], "go right": [4, 5, 6, 7, 7]}
    episodes = [toy_episode(cols, prompt) for prompt, cols in paths.items()]
    losses = train_video_model(model, episodes, steps=500, batch=16, lr=3e-3, seed=0, desc="tracked")
    assert losses[-1] < 0.25 * losses[0]
    assert track_located(model, episodes) == 1.0
    assert track_located(model, episodes, keyframes=4) == 1.0  # two chained chunks
    for (prompt, cols), ep in zip(paths.items(), episodes, strict=True):
        out = rollout(model, ep.latents[:1], [prompt], keyframes=4, sampling=Sampling.euler(10), seed=1,
                      gripper=ep.gripper[:1])[0]
        assert drawn_column(out.transpose(0, 1)[1:]) == cols[1:], prompt


def test_the_track_regressor_trains_alone_and_from_track_only_episodes():
    """`track_extra`: as many samples again per minibatch, read by the track regressor and not by the flow loss;
    `track_only`: the regressor (and the text encoder) learn, the video model's weights stay. Taught one path by
    the demos and the other by track-only episodes, the regressor follows both."""
    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=2)))
    left, right = toy_episode([4, 3, 2, 1, 0], "go left"), toy_episode([4, 5, 6, 7, 7], "go right")
    b = make_batch([left], model, 4, np.random.default_rng(0), track_extra=[right])
    assert b.flow.tolist() == [True] * 4 + [False] * 4 and b.track.shape == (8, 2, 2)
    assert set(b.prompts[4:]) <= {"go right", None} and set(b.prompts[:4]) <= {"go left", None}
    demos_only = b.select(b.flow)
    assert demos_only.z0.shape[0] == 4 and demos_only.prompts == b.prompts[:4] and demos_only.flow.all()
    _, logs = video_objective(model, b, gen=torch.Generator().manual_seed(0))
    torch.testing.assert_close(logs["loss"], flow_loss(model, demos_only, gen=torch.Generator().manual_seed(0)))
    with pytest.raises(ValueError, match="has none"):
        make_batch([left], VideoModel(TINY), 4, np.random.default_rng(0), track_extra=[right])
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    assert track_located(model, [left, right], keyframes=4) < 1.0
    train_video_model(model, [left], steps=300, batch=16, lr=3e-3, seed=0, desc="track", track_extra=[right],
                      track_only=True)
    assert track_located(model, [left, right], keyframes=4) == 1.0
    changed = {n.split(".")[0] for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed == {"track", "text"}, changed


def test_track_guidance_weighs_the_track_against_a_branch_without_it():
    """One Euler step from tau = 0 lands on the guided prediction itself, so a one-step sample shows the rule:
    uncond + guidance (cond - uncond) + (track_guidance - 1)(cond - no track); None and 1 are the plain sample,
    and a model that learnt to follow its track draws the gripper on it more strongly with track guidance."""
    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=1)))
    paths = {"left": [4, 3, 2, 1, 0], "right": [4, 5, 6, 7, 7]}
    episodes = [toy_episode(cols, "move it") for cols in paths.values()]
    z0 = episodes[0].latents[:1]
    track = torch.tensor([[centre(c) for c in paths["left"][1:3]]])

    def one_step(tg: float | None) -> torch.Tensor:
        gen = torch.Generator().manual_seed(3)
        sampling = replace(Sampling.euler(1, guidance=2.0), track_guidance=tg)
        return model.sample(z0, ["move it"], sampling, generator=gen, track=track)

    # a fresh track's stem weights are zero: no branch differs, whatever the weight
    torch.testing.assert_close(one_step(3.0), one_step(None))
    train_video_model(model, episodes, steps=150, batch=16, lr=3e-3, seed=0, desc="tracked")
    torch.testing.assert_close(one_step(1.0), one_step(None), rtol=0, atol=0)
    x = torch.randn(1, 2, 2, 4, 8, 8, generator=torch.Generator().manual_seed(3))
    tau, sigma = torch.zeros(1), torch.zeros(1)
    text, null = model.text_embedding(["move it"], 1), model.text_embedding(None, 1)
    with torch.no_grad():
        cond, uncond = model(x, tau, z0, text, sigma, None, track), model(x, tau, z0, null, sigma, None, track)
        no_track = model(x, tau, z0, text, sigma, None, None)
    expected = z0[:, :, None] + uncond + 2.0 * (cond - uncond) + 2.0 * (cond - no_track)
    torch.testing.assert_close(one_step(3.0), expected, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(one_step(3.0), one_step(None), atol=1e-3)

    def on_track(tg: float | None) -> float:
        """Mean agentview channel 0 on the track's cells minus the rest of the row, over the chunk."""
        sampling = replace(Sampling.euler(10), track_guidance=tg)
        out = model.sample(z0, ["move it"], sampling, generator=torch.Generator().manual_seed(1),
                           track=track)[0, 0, :, 0, ROW]  # (K, columns)
        cols = paths["left"][1:3]
        mask = torch.zeros_like(out, dtype=torch.bool)
        mask[torch.arange(2), torch.tensor(cols)] = True
        return float(out[mask].mean() - out[~mask].mean())

    assert on_track(2.0) > on_track(None) + 0.15


def hand_episode(zs: list[float], prompt: str) -> LatentEpisode:
    """The toy gripper on one fixed path in the agentview, while the hand's height `zs` (metres) decides the wrist
    view: its channel 1 is the height in track units everywhere (the wrist camera sees how high the hand is)."""
    cols = [4, 3, 2, 1, 0]
    ep = toy_episode(cols, prompt)
    state = np.array([[0.0, 0.05, z, 0.08] for z in zs], dtype=np.float32)
    for t, z in enumerate(zs):
        ep.latents[t, 1, 1] = z * HAND_SCALE
    return LatentEpisode(ep.latents, prompt, None, torch.cat([ep.gripper, hand_features(state)], dim=-1))


def test_a_hand_track_tells_the_wrist_view_the_hands_height():
    """Two episodes with the same first frame, prompt and agentview path, one descending and one hovering: only
    the hand's state tells them apart. A hand track's model draws each one's wrist view at its own height, the
    regressor learns the height from the prompt, and a track of the wrong width is a clear error."""
    torch.manual_seed(0)
    base = VideoModel(replace(TINY, track_hidden=16, track_blocks=2))
    model = with_track(base, hand=True)
    assert model.cfg.hand and track_dims(True) == 6
    x, z0 = torch.randn(2, 2, 2, 4, 8, 8), torch.randn(2, 2, 4, 8, 8)
    tau, sigma, text = torch.rand(2), torch.zeros(2), torch.randn(2, 16)
    points = torch.rand(2, 2, 6)
    torch.testing.assert_close(model(x, tau, z0, text, sigma, None, points), base(x, tau, z0, text, sigma))
    assert model.predict_track(z0, text, None, points[:, 0], torch.zeros(2)).shape == (2, 2, 6)
    with pytest.raises(ValueError, match="hand needs track"):
        replace(TINY, hand=True)
    pred, real = torch.zeros(1, 1, 6), torch.tensor([[[float("nan"), 0.0, 0.3, 0.0, 0.4, 0.0]]])
    assert float(track_loss(pred, real, torch.tensor([True]))) == pytest.approx(0.25)  # unseen centroid: hand only

    heights = {"go down": [0.20, 0.17, 0.14, 0.11, 0.08], "stay up": [0.20] * 5}
    same = [hand_episode(zs, "move it") for zs in heights.values()]  # one prompt: only the hand tells them apart
    train_video_model(model, same, steps=1000, batch=16, lr=3e-3, seed=0, desc="hand")
    drawn = {}
    for (name, zs), ep in zip(heights.items(), same, strict=True):
        out = rollout(model, ep.latents[:1], ["move it"], keyframes=4, sampling=Sampling.euler(10), seed=1,
                      given_track=ep.gripper[None, 1:])[0]
        drawn[name] = out[1, 1:, 1].mean(dim=(-2, -1))  # the wrist view's channel 1 per keyframe
        torch.testing.assert_close(drawn[name], torch.tensor(zs[1:]) * HAND_SCALE, atol=0.1, rtol=0)
        assert drawn_column(out.transpose(0, 1)[1:]) == [3, 2, 1, 0]  # the agentview follows the centroids
    assert float(drawn["stay up"][-1] - drawn["go down"][-1]) > 0.45  # 0.6 apart in the recorded states
    # told apart by their prompts, the regressor predicts each one's heights, chunk after chunk
    named = [hand_episode(zs, prompt) for prompt, zs in heights.items()]
    assert track_hand_height_error(model, named, keyframes=4) > 1.0  # cm: it never saw these prompts
    train_video_model(model, named, steps=300, batch=16, lr=3e-3, seed=0, desc="hand track", track_only=True)
    assert track_hand_height_error(model, named, keyframes=4) < 0.5
    with pytest.raises(ValueError, match="has 6 numbers per keyframe"):
        rollout(model, named[0].latents[:1], ["go down"], keyframes=2, sampling=Sampling.euler(2),
                gripper=named[0].gripper[:1, :2])


def test_a_delta_hand_track_tells_the_wrist_view_how_far_the_hand_moves():
    """Two episodes whose first frames, prompt, agentview path and future hand heights are alike, one starting
    above those heights and one below: the wrist view (channel 1: the height's change since the first frame) moves
    down in one and up in the other. Only the hand's start tells the first chunks apart, so a model that reads the
    future states alone draws their average, and one that reads them as changes from the start draws each."""
    starts = {"from above": 0.20, "from below": 0.12}
    episodes = []
    for z_start in starts.values():
        zs = [z_start, 0.16, 0.16, 0.16, 0.16]
        ep = hand_episode(zs, "move it")
        ep.latents[:, 1, 1] = (torch.tensor(zs) - z_start)[:, None, None] * HAND_SCALE * 5  # +-1 after the first
        episodes.append(ep)
    torch.testing.assert_close(episodes[0].latents[0], episodes[1].latents[0])
    torch.testing.assert_close(episodes[0].gripper[1:], episodes[1].gripper[1:])
    drawn = {}
    for delta in (True, False):
        torch.manual_seed(0)
        base = VideoModel(replace(TINY, track_hidden=16, track_blocks=1))
        model = with_track(base, hand=True, hand_delta=delta)
        assert model.cfg.hand_delta == delta
        if delta:  # before training it predicts what the base does, and the start is a required input
            x, z0, points = torch.randn(2, 2, 2, 4, 8, 8), torch.randn(2, 2, 4, 8, 8), torch.rand(2, 2, 6)
            tau, sigma, text = torch.rand(2), torch.zeros(2), torch.randn(2, 16)
            torch.testing.assert_close(model(x, tau, z0, text, sigma, None, points, points[:, 0]),
                                       base(x, tau, z0, text, sigma))
            with pytest.raises(ValueError, match="pass start="):
                model(x, tau, z0, text, sigma, None, points)
            with pytest.raises(ValueError, match="pass rollout"):
                rollout(model, z0[:1], ["move it"], keyframes=2, sampling=Sampling.euler(2),
                        given_track=episodes[0].gripper[None, 1:])
        train_video_model(model, episodes, steps=600, batch=16, lr=3e-3, seed=0, desc="hand delta")
        drawn[delta] = [float(rollout(model, ep.latents[:1], ["move it"], keyframes=2, sampling=Sampling.euler(10),
                                      seed=1, gripper=ep.gripper[:1], given_track=ep.gripper[None, 1:])
                              [0, 1, 1, 1].mean()) for ep in episodes]  # the wrist view's channel 1, keyframe 1
    assert drawn[True][0] < -0.8 and drawn[True][1] > 0.8, drawn  # recorded: -1 and +1
    assert abs(drawn[False][0] - drawn[False][1]) < 0.4, drawn  # the same input: about the same drawing
    with pytest.raises(ValueError, match="hand_delta needs hand"):
        replace(TINY, track=True, hand_delta=True)


def described(peak_speed_cms: float, first_event_s: float = 0.3) -> dict[str, str]:
    """The two sections a described motion is read from, as the grounded annotator words them."""
    return {"Action Sequence": f"Over 0.5 s the end-effector travels 12 cm: at {first_event_s} s it closes the "
                               f"fingers on the "
                               f"red cube; it finishes 8 cm above the table. The motion is smooth and steady (peak "
                               f"speed {peak_speed_cms:.0f} cm/s, RMS jerk 9 m/s^3).",
            "Environment Interaction": "The robot lifts carried cubes above the other objects before moving "
                                       "sideways, travelling at up to 20 cm and descending to 8 cm only above "
                                       "its targets; no unused object is near its path."}


def test_the_described_motion_tells_the_track_regressor_the_hands_pace():
    """Two episodes alike in first frame, prompt and agentview path whose hands descend at different paces: only
    their descriptions' peak speeds tell them apart. A regressor that reads the described motion predicts each
    one's heights; one that does not can only average them; a rollout without the motion is a clear error."""
    paces = {60.0: [0.20, 0.14, 0.08, 0.08, 0.08], 20.0: [0.20, 0.18, 0.16, 0.14, 0.12]}
    episodes = []
    for speed, zs in paces.items():
        ep = hand_episode(zs, "move it")
        ep.motion = motion_features(described(speed))
        episodes.append(ep)
    assert float(episodes[0].motion[0]) == pytest.approx(3.0)  # 60 cm/s over its 20 cm/s scale
    errors = {}
    for reads in (True, False):
        torch.manual_seed(0)
        model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=2)), hand=True, motion=reads)
        assert model.cfg.motion == reads
        train_video_model(model, episodes, steps=300, batch=16, lr=3e-3, seed=0, desc="motion", track_only=True)
        errors[reads] = track_hand_height_error(model, episodes, keyframes=4)
    assert errors[True] < 0.5 and errors[False] > 1.0, errors  # cm; the paces are 1.5-3 cm apart per keyframe
    with pytest.raises(ValueError, match="reads the described motion"):
        rollout(with_track(VideoModel(TINY), hand=True, motion=True), episodes[0].latents[:1], ["move it"],
                keyframes=2, sampling=Sampling.euler(2), gripper=episodes[0].gripper[:1])
    with pytest.raises(ValueError, match="motion needs track"):
        replace(TINY, motion=True)


def test_a_regressor_trained_with_motion_dropout_can_be_told_the_style_alone():
    """Two episodes alike in first frame, prompt, path and described style whose first gripper events come at
    different times: their descriptions' timing decides the hand's height. Trained with the timing dropped from a
    share of its samples, the regressor predicts each one's heights from the whole motion and, told the style alone
    (a prompt variation's rollout, `style_only`), a height between the two; a regressor trained on whole motions
    refuses an unknown feature."""
    timings = {0.2: [0.20, 0.14, 0.08, 0.08, 0.08], 0.8: [0.20, 0.20, 0.20, 0.14, 0.08]}
    episodes = []
    for first_event, zs in timings.items():
        ep = hand_episode(zs, "move it")
        ep.motion = motion_features(described(40.0, first_event))
        episodes.append(ep)
    style = motion_features(described(40.0, 0.2), style=True)
    assert torch.isnan(style[2:]).all() and torch.equal(style[:2], episodes[0].motion[:2])
    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=2)), hand=True, motion=True,
                       motion_dropout=0.3)
    batch = make_batch(episodes, model, 400, np.random.default_rng(0))
    dropped = torch.isnan(batch.motion).any(dim=1)
    assert 0.22 < float(dropped.float().mean()) < 0.38 and not torch.isnan(batch.motion[:, :2]).any()
    train_video_model(model, episodes, steps=1000, batch=16, lr=3e-3, seed=0, desc="dropout", track_only=True)
    assert track_hand_height_error(model, episodes, keyframes=4) < 0.5  # cm, told the whole motion

    def height(motion: torch.Tensor) -> float:
        """The predicted hand height (track units) at the first chunk's second keyframe."""
        with torch.no_grad():
            pred = model.predict_track(episodes[0].latents[:1], model.text_embedding(["move it"], 1), None,
                                       episodes[0].gripper[:1], torch.zeros(1), motion[None])
        return float(pred[0, 1, 4])

    early, late, told_style = height(episodes[0].motion), height(episodes[1].motion), height(style)
    assert early < told_style < late, (early, told_style, late)  # recorded 0.70 and 1.00
    whole = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=1)), hand=True, motion=True)
    with pytest.raises(ValueError, match="cannot read an unknown"):
        whole.predict_track(episodes[0].latents[:1], torch.zeros(1, 16), None, episodes[0].gripper[:1],
                            torch.zeros(1), style[None])
    with pytest.raises(ValueError, match="it needs motion"):
        replace(TINY, track=True, motion_dropout=0.3)


def test_a_rollout_draws_the_regressors_plan_and_its_hand_path_starts_at_the_first_state():
    """`planned_track` chains the regressor chunk by chunk (each from where the last one ended, at its time), a
    rollout told that plan (`RolloutInputs.plan`, as synthesize tells it) draws exactly what it draws untold, and a
    job's planned hand path (metres) starts at its first recorded state, batched or alone; a model without a hand
    track plans no hand path, one without a track no plan."""
    from dreamfoca.worldmodel.conditioning import RolloutInputs
    from dreamfoca.worldmodel.train import planned_track

    torch.manual_seed(0)
    model = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=2)), hand=True, hand_delta=True).eval()
    z0, text = torch.randn(1, 2, 4, 8, 8), model.text_embedding(["move it"], 1)
    frame = np.zeros((64, 64, 3), np.uint8)  # no gripper to be seen: the track starts without a centroid
    state = np.array([0.1, 0.0, 0.2, 0.04], np.float32)
    inputs = RolloutInputs(model, {0: {"agentview": frame, "wrist": frame}}, {0: state}, {})
    job = {"source_episode": 0, "source_task": "object_red_plate", "instruction": "put the red cube on the plate",
           "prompt": "move it", "is_variation": False}
    start = inputs.gripper([job])
    assert start.shape == (1, 6) and torch.isnan(start[0, 0])
    plan = planned_track(model, z0, text, None, start, keyframes=3)
    assert plan.shape == (1, 4, 6)  # two whole chunks of K = 2
    first = model.predict_track(z0, text, None, start, torch.zeros(1))
    second = model.predict_track(z0, text, None, first[:, -1], torch.full((1,), 2.0))  # 2 keyframes of stride 1
    torch.testing.assert_close(plan, torch.cat([first, second], dim=1))
    told = rollout(model, z0, ["move it"], keyframes=3, sampling=Sampling.euler(4), seed=1, gripper=start,
                   given_track=plan)
    untold = rollout(model, z0, ["move it"], keyframes=3, sampling=Sampling.euler(4), seed=1, gripper=start)
    torch.testing.assert_close(told, untold)
    torch.testing.assert_close(inputs.plan([job], z0, keyframes=3), plan)  # the plan synthesize draws along
    hand = inputs.planned_hands([job], z0, keyframes=3)
    np.testing.assert_array_equal(inputs.planned_hands([job], z0, keyframes=3, plan=plan), hand)
    assert hand.shape == (1, 4, 4)
    np.testing.assert_allclose(hand[0, 0], state, rtol=1e-6)
    np.testing.assert_allclose(hand[0, 1:], plan[0, :3, 2:].numpy() / HAND_SCALE, rtol=1e-5, atol=1e-7)
    # batched with another job, each job's path is its own
    other = {**job, "source_episode": 1, "prompt": "push it"}
    both = RolloutInputs(model, {**inputs.firsts, 1: inputs.firsts[0]}, {0: state, 1: state + 0.05}, {})
    pair = both.planned_hands([job, other], torch.cat([z0, -z0]), keyframes=3)
    np.testing.assert_allclose(pair[:1], hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pair[1, 0], state + 0.05, rtol=1e-6)
    assert not np.allclose(pair[1, 1:], hand[0, 1:], atol=1e-4)
    plain = RolloutInputs(with_track(VideoModel(TINY)), inputs.firsts, {}, {})
    with pytest.raises(ValueError, match="plans no hand path"):
        plain.planned_hands([job], z0, keyframes=3)
    assert RolloutInputs(VideoModel(TINY), inputs.firsts, {}, {}).plan([job], z0, keyframes=3) is None  # no track


def test_the_wrist_prior_shows_the_wrist_view_from_where_the_hand_goes():
    """Episodes whose wrist view is a random smooth field on the table, the hand moving down and aside at its own
    pace: each keyframe's wrist view is the first one reprojected to where the hand is. A model whose wrist view
    reads that reprojection (`wrist_prior`) starts as its base, reads nothing without a track, and learns those
    views better in the same steps than one told the hand's states alone."""
    from dreamfoca.worldmodel.reprojection import reproject
    from dreamfoca.worldmodel.train import validation_loss

    gen = torch.Generator().manual_seed(0)
    episodes = []
    for _ in range(16):
        field = torch.nn.functional.avg_pool2d(torch.randn(1, 4, 10, 10, generator=gen), 3, stride=1)[0] * 3
        step = torch.rand(3, generator=gen) * torch.tensor([0.02, 0.02, 0.03]) - torch.tensor([0.01, 0.01, 0.04])
        ep = hand_episode([0.2] * 5, "move it")
        hands = torch.tensor([0.0, 0.05, 0.2]) + torch.arange(5.0)[:, None] * step
        ep.gripper[:, 2:5] = hands * HAND_SCALE
        ep.latents[:, 1] = reproject(field[None], hands[:1], hands[None])[0]
        episodes.append(ep)
    torch.manual_seed(0)
    base = VideoModel(replace(TINY, track_hidden=16, track_blocks=1))
    model = with_track(base, hand=True, hand_delta=True, wrist_prior=True)
    x, z0, points = torch.randn(2, 2, 2, 4, 8, 8), torch.randn(2, 2, 4, 8, 8), torch.rand(2, 2, 6)
    tau, sigma, text = torch.rand(2), torch.zeros(2), torch.randn(2, 16)
    torch.testing.assert_close(model(x, tau, z0, text, sigma, None, points, points[:, 0]),
                               base(x, tau, z0, text, sigma))
    prior = model.wrist_prior(z0, points, points[:, 0])
    assert prior.shape == (2, 2, 8, 8, 8) and not prior[:, 0].any() and prior[:, 1].abs().sum() > 0
    assert not model.wrist_prior(z0, None, None).any()  # the branch without the track
    losses = {}
    for prior_on in (True, False):
        torch.manual_seed(0)
        tracked = with_track(VideoModel(replace(TINY, track_hidden=16, track_blocks=1)), hand=True, hand_delta=True,
                             wrist_prior=prior_on)
        train_video_model(tracked, episodes, steps=200, batch=16, lr=3e-3, seed=0, desc="wrist prior")
        errors = [float(((rollout(tracked, ep.latents[:1], ["move it"], keyframes=2, sampling=Sampling.euler(8),
                                  seed=1, gripper=ep.gripper[:1], given_track=ep.gripper[None, 1:])[0, 1, 1:]
                          - ep.latents[1:3, 1]) ** 2).mean()) for ep in episodes]
        losses[prior_on] = (validation_loss(tracked, episodes), float(np.mean(errors)))
    assert losses[True][1] < 0.75 * losses[False][1], losses  # the wrist views drawn, mean squared error
    with pytest.raises(ValueError, match="wrist_prior needs hand_delta"):
        replace(TINY, track=True, hand=True, wrist_prior=True)
