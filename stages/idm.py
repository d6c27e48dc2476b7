"""Stages `idm` and `igm`: DreamGen's branch — label synthetic videos with an IDM, train a policy on them.

`idm` trains on every action-labelled episode available (play + the regime's demos) and reports held-out
action error on fresh expert episodes, on real frames and on V-decoder reconstructions (generated frames
look like the latter). `igm` labels each kept synthetic video by a sliding window, writes a pseudo-labelled
LeRobot dataset, and trains the IGM policy on real + pseudo-labelled data with the baseline's policy, loop
and budget.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import torch

from dreamfoca.data.frames import load_video_frames
from dreamfoca.data.lerobot_io import IMAGE_KEY, ROI_KEY, DatasetError, open_dataset, write_dataset
from dreamfoca.data.recording import Episode
from dreamfoca.eval.plots import loss_curves
from dreamfoca.idm.label import LabellingError, label_error, label_video
from dreamfoca.idm.model import IDMConfig, InverseDynamics
from dreamfoca.idm.train import action_error, train_idm
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic
from dreamfoca.policy.data import Mixture, PolicyData, concat_data, instruction_ids, load_policy_data
from dreamfoca.policy.train import TrainSpec
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.vision.encoder import load_module, save_checkpoint, to_tensor, to_uint8
from dreamfoca.worldmodel.data import encoded_dataset, read_rows
from stages.finetune_video import heldout_episodes
from stages.policy import (
    adaptation_needs,
    feature_cache,
    initial_model,
    load_v,
    policy_config,
    regime_episodes,
    set_state_stats,
    train_and_save,
)


def _episode_data(episodes: list[Episode], grids: list[torch.Tensor]) -> PolicyData:
    lengths = np.array([len(e) for e in episodes])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    names = [e.instruction for e in episodes]
    return PolicyData(grids=torch.cat(grids), state=torch.from_numpy(np.concatenate([e.state for e in episodes])),
                      action=torch.from_numpy(np.concatenate([e.action for e in episodes])), roi=None, starts=starts,
                      ends=starts + lengths, instructions=names, task_ids=instruction_ids(names))


def run_idm(ctx: StageContext) -> None:
    c = ctx.cfg
    i = c.idm
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    play = load_policy_data(ctx.inputs["play"] / "dataset", vision, vision_hash, feature_cache(ctx))
    demos = load_policy_data(ctx.inputs["demos"] / "dataset", vision, vision_hash, feature_cache(ctx),
                             episodes=regime_episodes(ctx.inputs["demos"], c.regime))
    data = concat_data([play, demos])
    torch.manual_seed(training_seed(c))
    model = InverseDynamics(IDMConfig(channels=c.vision.channels, horizon=i.horizon, objective=i.objective))
    set_state_stats(model, data)
    spec = TrainSpec(steps=i.steps, batch=i.batch, lr=i.lr, seed=training_seed(c))
    losses = train_idm(model, data, spec, log=ctx.logger.info, track=ctx.tracker.writer("idm"))
    model_hash = save_checkpoint(ctx.out_dir / "idm.pt", "idm", asdict(model.cfg), model.state_dict(),
                                 {"vision_hash": vision_hash, "horizon": i.horizon})
    held = heldout_episodes(list(TARGET_TASKS), i.heldout_per_task, c.worldmodel.heldout_seed_start,
                            c.sim.image_size, c.sim.max_steps)
    eps = [e for e, _, _ in held]
    real = [torch.stack([vision.encode_uint8(e.images[cam]) for cam in CAMERAS], 1) for e in eps]
    recon = [torch.stack([vision.encode_uint8(to_uint8(vision.decode(vision.encode(to_tensor(e.images[cam])))))
                          for cam in CAMERAS], 1) for e in eps]
    loss_curves({"idm": losses}, ctx.out_dir / "loss.png", f"idm ({i.objective}, H={i.horizon})")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "objective": i.objective, "horizon": i.horizon, "train_frames": data.frames, "train_episodes": data.episodes,
        "play_episodes": play.episodes, "demo_episodes": demos.episodes, "model_hash": model_hash,
        "vision_hash": vision_hash, "final_loss": float(np.mean(losses[-50:])), "heldout_episodes": len(eps),
        "heldout_real": action_error(model, _episode_data(eps, real)),
        "heldout_reconstructed": action_error(model, _episode_data(eps, recon)),
        # what IGM's labels of perfect (oracle) videos get: keyframes every stride steps, sliding-window labels
        "heldout_oracle_video_labels": label_error(model, [(z, e.action) for z, e in zip(real, eps, strict=True)],
                                                   c.worldmodel.stride, seed=training_seed(c)),
    })


def load_idm(path) -> tuple[InverseDynamics, dict]:
    return load_module(path, "idm", lambda cfg: InverseDynamics(IDMConfig(**cfg)))


def _dataset_videos(root, vision, vision_hash: str, cache, episodes: list[int] | None, step: int):
    """Per episode (index, V latents, frames, boxes) of every `step`-th row: the synthetic set as written
    (step 1), real demo videos at the synthetic videos' keyframe stride."""
    ds = open_dataset(root, required=[IMAGE_KEY.format(cam) for cam in CAMERAS], check_videos=False)
    latents = encoded_dataset(root, vision, vision_hash, cache)
    frames = {cam: load_video_frames(ds, IMAGE_KEY.format(cam)) for cam in CAMERAS}
    rois = {cam: np.asarray(ds.hf_dataset[ROI_KEY.format(cam)], dtype=np.float32) for cam in CAMERAS}
    bounds = [(int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in ds.meta.episodes]
    picked = list(range(len(bounds))) if episodes is None else list(episodes)
    for k in picked:
        lo, hi = bounds[k]
        rows = np.arange(lo, hi, step)
        yield (k, latents[k][::step], {cam: frames[cam][rows] for cam in CAMERAS},
               {cam: rois[cam][rows] for cam in CAMERAS})


def pseudo_label(ctx: StageContext, vision, vision_hash) -> tuple[int, dict]:
    """Label every video of `igm.pseudo_source` with the IDM: the kept synthetic videos, or (`real`) the regime's
    own demo videos at the synthetic videos' keyframe stride, their actions dropped. Writes `pseudo_dataset` at
    control rate, each keyframe held over `stride` steps (samples start on keyframes only, see `run_igm`)."""
    c = ctx.cfg
    idm, extra = load_idm(ctx.inputs["idm"] / "idm.pt")
    if extra.get("vision_hash") != vision_hash:
        raise LabellingError(f"the IDM in {ctx.inputs['idm']} was trained on another V; rerun stage=idm force=true")
    stride = c.worldmodel.stride
    if c.igm.pseudo_source == "real":
        demos = ctx.inputs["demos"]
        rows = {r["episode_index"]: {**r, "source_task": r["task_name"]} for r in read_rows(demos / "episodes.jsonl")}
        picked = regime_episodes(demos, c.regime)
        videos = _dataset_videos(demos / "dataset", vision, vision_hash, feature_cache(ctx), picked, stride)
        count = len(picked)
    else:
        syn = ctx.inputs["synthesize"]
        stats = json.loads((syn / "synth_stats.json").read_text())
        if stats["kept"] == 0:
            raise DatasetError(f"the synthetic dataset in {syn} is empty (the critic kept 0 of {stats['rollouts']} "
                               f"rollouts); lower critic.threshold")
        if stats["fps"] * stride != CONTROL_HZ:
            raise LabellingError(f"the synthetic videos run at {stats['fps']} fps, not {CONTROL_HZ} / "
                                 f"worldmodel.stride={stride}; rerun synthesize")
        rows = dict(enumerate(read_rows(syn / "episodes.jsonl")))
        videos = _dataset_videos(syn / "dataset", vision, vision_hash, feature_cache(ctx), None, 1)
        count = stats["kept"]
    magnitudes = []

    def episodes():
        for k, lat, frames, roi in videos:
            actions, states = label_video(idm, lat, stride, seed=training_seed(c) * 100_003 + k)
            hold = np.minimum(np.arange(len(actions)) // stride, len(lat) - 1)
            magnitudes.append(float(np.linalg.norm(actions[:, :3], axis=1).mean()))
            r = rows[k]
            yield Episode(task_name=r["source_task"], instruction=r["instruction"], seed=r["seed"], success=True,
                          images={cam: frames[cam][hold] for cam in CAMERAS}, state=states, action=actions,
                          roi={cam: roi[cam][hold] for cam in CAMERAS}, meta={"source_episode": k})
    n = write_dataset(episodes(), ctx.out_dir / "pseudo_dataset", c.sim.image_size, repo_id="dreamfoca/pseudo",
                      overwrite=True, total=count, desc="pseudo-labelled dataset")
    return n, {"stride": stride, "idm_horizon": idm.cfg.horizon, "pseudo_source": c.igm.pseudo_source,
               "mean_pseudo_speed": float(np.mean(magnitudes))}


def run_igm(ctx: StageContext) -> None:
    c = ctx.cfg
    vision, vision_hash = load_v(ctx.inputs["pretrain"])
    n, label_info = pseudo_label(ctx, vision, vision_hash)
    # the pseudo-labelled rows hold each keyframe over `stride` control steps: a sample starts only on a keyframe,
    # so its action chunk a_c.. is the one the IDM labelled from that very frame
    pseudo = load_policy_data(ctx.out_dir / "pseudo_dataset", vision, vision_hash, feature_cache(ctx),
                              sample_stride=label_info["stride"])
    real = load_policy_data(ctx.inputs["demos"] / "dataset", vision, vision_hash, feature_cache(ctx),
                            episodes=regime_episodes(ctx.inputs["demos"], c.regime))
    frac = c.igm.synthetic_fraction
    mixture = Mixture([real, pseudo], [1.0 - frac, frac])
    torch.manual_seed(training_seed(c))
    model = initial_model(ctx, policy_config(c), real)
    train_and_save(ctx, model, mixture, frozenset({"fm"}), c.policy.steps,
                   {"stage": "igm", "regime": c.regime, "init": c.policy.init, "vision_hash": vision_hash,
                    "pseudo_episodes": n, "synthetic_fraction": frac, **label_info})


register(Rule(
    name="idm", run=run_idm, needs=("pretrain", "play", "demos"), version="1",
    doc="inverse dynamics model (frames t, t+H -> a_t..a_{t+H-1}) on play + the regime's demos, held-out error",
    keys=("seed", "train_seed", "regime", "vision.channels", "sim.image_size", "sim.max_steps", "idm.horizon",
          "idm.objective", "idm.steps", "idm.batch", "idm.lr", "idm.heldout_per_task", "worldmodel.heldout_seed_start",
          "worldmodel.stride"),
    outputs=("idm.pt", "metrics.json", "loss.png")))
def _igm_needs(cfg) -> tuple[str, ...]:
    """The synthetic videos unless the pseudo-labels are of the regime's real demo videos."""
    videos = () if cfg.igm.pseudo_source == "real" else ("synthesize",)
    return adaptation_needs("pretrain", "demos", *videos, "idm")(cfg)


register(Rule(
    name="igm", run=run_igm, needs=("pretrain", "demos", "synthesize", "idm", "pretrain_policy"),
    version="4", dynamic_needs=_igm_needs,
    doc="pseudo-label synthetic videos with the IDM and train the IGM policy on real + pseudo-labelled data",
    keys=("seed", "train_seed", "regime", "vision.channels", "sim.image_size", "policy.hidden", "policy.heads",
          "policy.layers", "policy.expert_layers", "policy.chunk", "policy.batch", "policy.lr", "policy.steps",
          "policy.init", "igm.synthetic_fraction", "igm.pseudo_source", "worldmodel.stride"),
    runtime_keys=("policy.checkpoint_every",), outputs=("policy.pt", "metrics.json", "loss.png", "pseudo_dataset"),
    distributed=True))
