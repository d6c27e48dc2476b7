"""Training and rollout of the video model on cached V features (frozen-encoder features, never re-encoded)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from dreamfoca.annotate.motion import style_only
from dreamfoca.tracking import Track
from dreamfoca.training import RESUME_EVERY, Optimisation, fit
from dreamfoca.worldmodel.model import Sampling, VideoModel
from dreamfoca.worldmodel.track import TRACK_JITTER, track_dims, track_loss


@dataclass
class LatentEpisode:
    """Standardised V features of one episode: (T, 2, C, h, w) for (agentview, wrist), its prompt, the
    instruction grounding maps of its first frame (2, G, h, w), or None for a model without grounding, and the
    agentview gripper's centroid in every frame (T, 2, NaN where unseen), or None for a model without a track, and
    the motion its description states (MOTION_DIMS,), or None for a model whose track regressor reads none."""

    latents: torch.Tensor
    prompt: str
    grounding: torch.Tensor | None = None
    gripper: torch.Tensor | None = None
    motion: torch.Tensor | None = None


class VideoBatch(NamedTuple):
    """A training batch: first frames z0 (B, 2, C, h, w) with conditioning noise `sigma` (B,), residual targets
    (B, 2, K, C, h, w), prompts (None: dropped), grounding maps (B, 2, G, h, w) or None; for a model with a track,
    the gripper's centroid in z0's frame (B, 2) and in the K target keyframes (B, K, 2), the episode's first frame
    (B, 2, C, h, w, without noise) and z0's frames since it (B,), else None; the episodes' described motion
    (B, MOTION_DIMS) for a track regressor that reads it, else None. `flow` (B,) marks the samples the video
    model's flow loss reads (None: all); the others only teach the track regressor."""

    z0: torch.Tensor
    residual: torch.Tensor
    prompts: list[str | None]
    sigma: torch.Tensor
    grounding: torch.Tensor | None
    gripper: torch.Tensor | None = None
    track: torch.Tensor | None = None
    first: torch.Tensor | None = None
    elapsed: torch.Tensor | None = None
    flow: torch.Tensor | None = None
    motion: torch.Tensor | None = None

    def select(self, keep: torch.Tensor) -> VideoBatch:
        """The samples `keep` (B,) marks, every field alike."""
        idx = keep.nonzero().flatten().tolist()
        return VideoBatch(*(x[keep] if isinstance(x, torch.Tensor) else [x[i] for i in idx] if isinstance(x, list)
                            else x for x in self))


def chunk_targets(length: int, start: int, keyframes: int, stride: int) -> np.ndarray:
    """Indices of the K keyframes after `start`, held at the last frame past the episode end."""
    return np.minimum(start + stride * np.arange(1, keyframes + 1), length - 1)


def make_batch(episodes: list[LatentEpisode], model: VideoModel, batch: int, rng: np.random.Generator,
               text_dropout: float = 0.1, cond_noise: float = 0.3, extra: list[LatentEpisode] | None = None,
               extra_share: float = 0.0, track_extra: list[LatentEpisode] | None = None) -> VideoBatch:
    """A `VideoBatch`; a dropped prompt (None) drops its grounding maps too (zeros), so the unconditional branch
    of guidance knows no instruction.

    With `extra`, round(`extra_share` x batch) of the samples come from those episodes, the rest from
    `episodes` (without, the draws are exactly those of a batch from `episodes` alone). With `track_extra` (a
    model with a track), `batch` more samples from those episodes follow, for the track regressor alone
    (`VideoBatch.flow` false); the draws before them are unchanged."""
    cfg = model.cfg
    g = cfg.grounding_channels
    if track_extra and not cfg.track:
        raise ValueError("track_extra episodes teach a track regressor, and this video model has none")
    n_extra = round(extra_share * batch) if extra else 0
    pool = [*episodes, *(extra or []), *(track_extra or [])]
    if g and any(ep.grounding is None for ep in pool):
        raise ValueError("the video model reads grounding maps but some episodes have none; "
                         "build them with grounding.instruction_maps")
    if cfg.track and any(ep.gripper is None for ep in pool):
        raise ValueError("the video model follows a gripper track but some episodes have no gripper centroids; "
                         "build them with data.gripper_tracks")
    if cfg.motion and any(ep.motion is None for ep in pool):
        raise ValueError("the track regressor reads the described motion but some episodes have none; build them "
                         "with data.demo_episodes / suite_episodes(..., motion=True)")
    chosen = [episodes[e] for e in rng.integers(0, len(episodes), batch - n_extra)]
    if n_extra:
        chosen += [extra[e] for e in rng.integers(0, len(extra), n_extra)]
    n_flow = len(chosen)
    if track_extra:
        chosen += [track_extra[e] for e in rng.integers(0, len(track_extra), batch)]
    z0s, targets, prompts, sigmas, maps, now, future, firsts, elapsed = [], [], [], [], [], [], [], [], []
    for ep in chosen:
        t = int(rng.integers(0, len(ep.latents)))
        idx = chunk_targets(len(ep.latents), t, cfg.keyframes, cfg.stride)
        z0s.append(ep.latents[t])
        targets.append(ep.latents[idx].transpose(0, 1) - ep.latents[t][:, None])
        keep_text = rng.random() >= text_dropout
        prompts.append(ep.prompt if keep_text else None)
        sigmas.append(rng.uniform(0, cond_noise) if rng.random() < 0.5 else 0.0)
        if g:
            maps.append(ep.grounding if keep_text else torch.zeros_like(ep.grounding))
        if cfg.track:
            now.append(ep.gripper[t])
            future.append(ep.gripper[idx])
            firsts.append(ep.latents[0])
            elapsed.append(t)
    z0 = torch.stack(z0s)
    sigma = torch.tensor(sigmas, dtype=torch.float32)
    z0 = z0 + sigma[:, None, None, None, None] * torch.randn_like(z0)
    batch_out = VideoBatch(z0, torch.stack(targets), prompts, sigma, torch.stack(maps) if g else None)
    if not cfg.track:
        return batch_out
    flow = torch.arange(len(chosen)) < n_flow if track_extra else None
    motion = torch.stack([ep.motion for ep in chosen]) if cfg.motion else None
    if motion is not None and cfg.motion_dropout:  # the task's timing unknown with that probability (track.py)
        drop = torch.from_numpy(rng.random(len(chosen)) < cfg.motion_dropout)
        motion = torch.where(drop[:, None], torch.from_numpy(style_only(motion.numpy())), motion)
    return batch_out._replace(gripper=torch.stack(now), track=torch.stack(future), first=torch.stack(firsts),
                              elapsed=torch.tensor(elapsed, dtype=torch.float32), flow=flow, motion=motion)


def encode_prompts(model: VideoModel, prompts: list[str | None]) -> torch.Tensor:
    have = [p for p in prompts if p is not None]
    emb = model.text.encode(have) if have else None
    out, j = [], 0
    for p in prompts:
        if p is None:
            out.append(model.null_text)
        else:
            out.append(emb[j])
            j += 1
    return torch.stack(out)


def motion_weights(residual: torch.Tensor, weight: float) -> torch.Tensor:
    """Per-cell loss weights (B, 2, K, 1, h, w): 1 + `weight` x the cell's change from the first frame (mean |r|
    over channels) relative to the mean change of that keyframe's cells, so the few cells where the gripper and
    the moved object are count as much as the static table around them."""
    change = residual.abs().mean(dim=3, keepdim=True)
    return 1.0 + weight * change / (change.mean(dim=(-2, -1), keepdim=True) + 1e-6)


def flow_loss(model: VideoModel, b: VideoBatch, gen: torch.Generator | None = None, motion_weight: float = 0.0,
              text: torch.Tensor | None = None) -> torch.Tensor:
    """The clean-sample flow-matching loss of a batch; with `motion_weight` > 0, weighted toward the moving
    cells (`motion_weights`, normalised so the weights average to 1). A model with a track reads the batch's
    real track, jittered by TRACK_JITTER (teacher forcing), from the real point its chunk starts at. `text`: the
    prompts' embedding, if already made."""
    n = b.z0.shape[0]
    tau = torch.rand(n, generator=gen).to(b.z0.device)  # drawn on the CPU (the checkpointed generator)
    eps = torch.randn(b.residual.shape, generator=gen).to(b.z0.device)
    t = tau[:, None, None, None, None, None]
    x_tau = t * b.residual + (1 - t) * eps
    track = None
    if model.cfg.track:
        track = b.track + TRACK_JITTER * torch.randn(b.track.shape, generator=gen).to(b.track.device)
    text = encode_prompts(model, b.prompts) if text is None else text
    start = b.gripper if model.cfg.track else None
    pred = model(x_tau, tau, b.z0, text, b.sigma, b.grounding, track, start).float()  # float32 under autocast too
    if not motion_weight:
        return torch.nn.functional.mse_loss(pred, b.residual)
    w = motion_weights(b.residual, motion_weight)
    return ((pred - b.residual) ** 2 * w).mean() / w.mean()


def video_objective(model: VideoModel, b: VideoBatch, motion_weight: float = 0.0,
                    gen: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(loss, logs) of a batch: the flow loss, plus for a model with a track the track regressor's loss on the
    samples whose prompt was kept (its gradient reaches the text encoder, not the video model's weights)."""
    text = encode_prompts(model, b.prompts)
    if b.flow is None:
        flow = flow_loss(model, b, gen=gen, motion_weight=motion_weight, text=text)
    else:  # the track-only samples stay out of the flow loss
        flow = flow_loss(model, b.select(b.flow), gen=gen, motion_weight=motion_weight, text=text[b.flow])
    if not model.cfg.track:
        return flow, {"loss": flow}
    err = track_objective(model, b, text)
    return flow + err, {"loss": flow, "track": err}


def track_objective(model: VideoModel, b: VideoBatch, text: torch.Tensor | None = None) -> torch.Tensor:
    """The track regressor's loss on a batch's samples whose prompt was kept (`track.track_loss`). `text`: the
    prompts' embedding, if already made."""
    text = encode_prompts(model, b.prompts) if text is None else text
    keep = torch.tensor([p is not None for p in b.prompts], device=b.z0.device)
    pred = model.predict_track(b.first, text, b.grounding, b.gripper, b.elapsed, b.motion)
    return track_loss(pred, b.track, keep)


def train_video_model(model: VideoModel, episodes: list[LatentEpisode], steps: int, batch: int, lr: float,
                      seed: int, log: Callable[[str], None] | None = None,
                      desc: str = "video model", track: Track | None = None, device: str = "cpu",
                      state_path: Path | None = None, checkpoint_every: int = RESUME_EVERY,
                      motion_weight: float = 0.0, extra: list[LatentEpisode] | None = None,
                      extra_share: float = 0.0, track_extra: list[LatentEpisode] | None = None,
                      track_only: bool = False, precision: str | None = None) -> list[float]:
    """Train the video model's trainable parameters in place (flow matching on keyframe residuals, weighted
    toward moving cells by `motion_weight`; `extra_share` of every minibatch from the `extra` episodes; as many
    samples again from `track_extra` for the track regressor alone, see `make_batch`); with `track_only` the
    track regressor (and the text encoder it reads) alone, on its loss alone. `precision`: None (float32) or
    `bf16` autocast (`Optimisation.autocast`). With `state_path` it resumes from (and keeps) a resume state
    there, written every `checkpoint_every` steps and every `RESUME_SECONDS`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def objective(b: VideoBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if track_only:
            err = track_objective(model, b)
            return err, {"loss": err}
        return video_objective(model, b, motion_weight)

    opt = Optimisation(steps=steps, lr=lr, schedule="one_cycle", warmup=0.1, clip=1.0, fused=False,
                       checkpoint_every=checkpoint_every, autocast=precision)

    def batches(r: np.random.Generator):
        return make_batch(episodes, model, batch, r, extra=extra, extra_share=extra_share, track_extra=track_extra)

    history = fit(model, objective, batches, opt, rng, state_path=state_path, desc=desc, log=log, track=track,
                  hint="lower the video model's learning rate", device=device)
    return history["loss"]


@torch.no_grad()
def validation_loss(model: VideoModel, episodes: list[LatentEpisode], batches: int = 4, batch: int = 32,
                    seed: int = 123) -> float:
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    model.eval()
    vals = [flow_loss(model, make_batch(episodes, model, batch, rng, text_dropout=0.0, cond_noise=0.0), gen=gen)
            for _ in range(batches)]
    return float(torch.stack(vals).mean())


@torch.no_grad()
def planned_track(model: VideoModel, z0: torch.Tensor, text: torch.Tensor, grounding: torch.Tensor | None,
                  gripper: torch.Tensor, keyframes: int, motion: torch.Tensor | None = None) -> torch.Tensor:
    """The track regressor's plan for `keyframes` future keyframes, whole chunks of it: (B, ceil(keyframes / K) · K,
    dims). Each chunk is predicted from the episode's first frame z0 (B, 2, C, h, w), the text embedding, the
    grounding maps and the point where the previous chunk ended (the first from `gripper`, `track.track_points` of
    the first frame), at its time since the first frame. It never reads a generated frame, so it is the path a
    rollout's video is told to draw, and it can be computed without drawing one."""
    chunks, point = [], gripper
    for first in range(0, keyframes, model.cfg.keyframes):
        elapsed = torch.full((z0.shape[0],), float(first * model.cfg.stride), device=z0.device)
        chunks.append(model.predict_track(z0, text, grounding, point, elapsed, motion))
        point = chunks[-1][:, -1]
    return torch.cat(chunks, dim=1)


@torch.no_grad()
def rollout(model: VideoModel, z0: torch.Tensor, prompts: list[str], keyframes: int, sampling: Sampling,
            seed: int = 0, grounding: torch.Tensor | None = None, gripper: torch.Tensor | None = None,
            given_track: torch.Tensor | None = None, motion: torch.Tensor | None = None) -> torch.Tensor:
    """Chain chunks until `keyframes` future keyframes exist: (B, 2, 1 + keyframes, C, h, w) incl. the first.

    `grounding` (B, 2, G, h, w): the first frame's instruction maps, used for every chunk. `gripper` (B, 2): the
    first agentview frame's gripper centroid (`track.track_points`, NaN where unseen; (B, 6) with the hand's
    state for a hand track), for a model with a track:
    each chunk follows its part of the regressor's plan (`planned_track`), unless `given_track`
    (B, >= keyframes, 2) gives every future keyframe's centroid (a recorded track: how faithfully the model draws
    the gripper where it is told, apart from where the regressor would put it; held at its last point past its
    end; a model with `hand_delta` then also needs `gripper`, the point the first chunk starts from). `motion`
    (B, MOTION_DIMS): the described motion (`annotate.motion`), for a model whose track regressor
    reads it (ignored by any other). Every chunk is drawn as `sampling` says (`VideoModel.sample`). Computed on
    the model's device, returned on z0's; the noise comes from a CPU generator, the same on every device."""
    if model.cfg.grounding_channels and grounding is None:
        raise ValueError("this video model reads grounding maps; pass rollout(..., grounding=instruction_maps(...))")
    if model.cfg.track and gripper is None and given_track is None:
        raise ValueError("this video model follows a gripper track; pass rollout(..., gripper=track_points(...))")
    if model.cfg.hand_delta and gripper is None:
        raise ValueError("this video model reads the hand's changes from where each chunk starts; pass rollout(..., "
                         "gripper=track_points(frames, states)) with given_track too")
    if model.cfg.motion and motion is None and given_track is None:
        raise ValueError("this video model's track regressor reads the described motion; pass rollout(..., "
                         "motion=described_motion(sections))")
    dims = track_dims(model.cfg.hand)
    given = gripper if given_track is None else given_track
    if model.cfg.track and given.shape[-1] != dims:
        raise ValueError(f"this video model's track has {dims} numbers per keyframe (the centroid"
                         f"{' and the hand state' if model.cfg.hand else ''}), got {given.shape[-1]}; build it with "
                         f"track.track_points(frames{', states' if model.cfg.hand else ''})")
    if given_track is not None and (not model.cfg.track or given_track.shape[1] < keyframes):
        raise ValueError(f"given_track needs a video model with a track and >= {keyframes} keyframes of centroids, "
                         f"got {'no track' if not model.cfg.track else given_track.shape[1]}")
    gen = torch.Generator().manual_seed(seed)
    device, back = next(model.parameters()).device, z0.device
    z0 = z0.to(device)
    grounding = None if grounding is None else grounding.to(device)
    text = model.text_embedding(prompts, len(prompts)) if model.cfg.track else None
    motion = motion.to(device) if model.cfg.motion and motion is not None else None  # others read none
    frames = [z0[:, :, None]]
    current, have = z0, 0
    # the track point the chunk starts from: what the hand-delta FiLM reads and where the regressor's track goes on
    start = gripper.to(device) if model.cfg.track and gripper is not None else None
    if given_track is None and model.cfg.track:
        given_track = planned_track(model, z0, text, grounding, start, keyframes, motion)
    while have < keyframes:
        track = None
        if given_track is not None:
            held = np.minimum(np.arange(have, have + model.cfg.keyframes), given_track.shape[1] - 1)
            track = given_track[:, held].to(device)
        chunk = model.sample(current, prompts, sampling, generator=gen, grounding=grounding, track=track, start=start)
        start = None if track is None else track[:, -1]
        frames.append(chunk)
        have += chunk.shape[2]
        current = chunk[:, :, -1]
    return torch.cat(frames, dim=2)[:, :, : 1 + keyframes].to(back)
