"""Stages `idm` and `igm`: DreamGen's branch — label synthetic videos with an IDM, train a policy on them.

`idm` trains on every action-labelled episode available (play + the regime's demos) and reports held-out
action error on fresh expert episodes, on real frames and on V-decoder reconstructions (generated frames
look like the latter), and the replay consistency of its labels of those episodes' videos: the share whose
labels, replayed open loop, achieve the episode's instruction. `igm` labels each kept synthetic video
(`igm.labels`: the hand path the IDM reads, its sliding-window chunks, or the path the video was made from),
writes a pseudo-labelled LeRobot dataset, and trains the IGM policy on real + pseudo-labelled data with the
baseline's policy, loop and budget.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from dreamfoca.artifacts import Demos, IDMArtifact, Pretrain, Suite, Synthetic
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.data.lerobot_io import write_dataset
from dreamfoca.eval.plots import loss_curves
from dreamfoca.eval.replay import replay_consistency, replay_summary
from dreamfoca.idm import LABELS, PLAN
from dreamfoca.idm.label import (
    LabelledVideo,
    LabellingError,
    dataset_videos,
    episode_replay_jobs,
    idm_labeller,
    label_error,
    pseudo_episodes,
)
from dreamfoca.idm.model import IDMConfig, InverseDynamics
from dreamfoca.idm.train import action_error, follow_gain, idm_optimisation, train_idm
from dreamfoca.pipeline.config import training_seed
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.policy.configuration import FM, PolicyConfig
from dreamfoca.policy.data import Mixture, concat_data, episodes_data
from dreamfoca.policy.recipes import (
    PolicyInputs,
    adaptation_needs,
    base_policy,
    initial_model,
    set_state_stats,
    train_and_save,
)
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.vision.encoder import save_checkpoint, to_tensor, to_uint8
from dreamfoca.worldmodel.data import state_action_columns


def _heldout_errors(model: InverseDynamics, vision, c) -> dict:
    """Held-out action error on fresh expert episodes, on real frames and on V-decoder reconstructions (generated
    frames look like these); then, per way of labelling a video (igm.labels), the labels IGM gives those
    episodes' videos at the keyframe stride against the expert's actions (`oracle_video_labels`: what a perfect
    world model's videos are worth), and how many of them replay open loop to the instruction."""
    held = heldout_episodes(list(TARGET_TASKS), c.idm.heldout_per_task, c.worldmodel.heldout_seed_start,
                            c.sim.image_size, c.sim.max_steps)
    eps = [e for e, _, _ in held]
    real = [torch.stack([vision.encode_uint8(e.images[cam]) for cam in CAMERAS], 1) for e in eps]
    recon = [torch.stack([vision.encode_uint8(to_uint8(vision.decode(vision.encode(to_tensor(e.images[cam])))))
                          for cam in CAMERAS], 1) for e in eps]
    stride, seed = c.worldmodel.stride, training_seed(c)

    def replays(latents: list[torch.Tensor], labels: str) -> dict:
        return replay_consistency(episode_replay_jobs(model, eps, latents, stride, labels, seed))

    return {"heldout_episodes": len(eps),
            "heldout_real": action_error(model, episodes_data(eps, real)),
            "heldout_reconstructed": action_error(model, episodes_data(eps, recon)),
            "heldout_labels": {labels: {
                "oracle_video_labels": label_error(model, [(z, e.action) for z, e in zip(real, eps, strict=True)],
                                                   stride, labels, seed=seed),
                "replay_real": replays(real, labels), "replay_reconstructed": replays(recon, labels)}
                for labels in LABELS}}


def run_idm(ctx: StageContext) -> None:
    c = ctx.cfg
    pre = Pretrain(ctx.inputs["pretrain"], ctx.device)
    inputs = PolicyInputs(pre.vision, pre.vision_hash, ctx.feature_cache)
    demos = Demos(ctx.inputs["demos"])
    sources = [(Suite(ctx.inputs["play"]).dataset, None), (demos.dataset, demos.regime(c.regime))]
    play, real = (inputs.dataset(root, episodes=picked) for root, picked in sources)
    data = concat_data([play, real])
    degraded = None
    if c.idm.blur:  # the same frames blurred: generated frames are smeared, and a reader of sharp ones misreads them
        degraded = concat_data([inputs.dataset(root, episodes=picked, blur=c.idm.blur)
                                for root, picked in sources]).grids
    torch.manual_seed(training_seed(c))
    model = InverseDynamics(IDMConfig.from_cfg(c))
    set_state_stats(model, data)
    model.follow_gain.fill_(follow_gain(data))
    state_path = ctx.out_dir / "train_state.pt"  # a killed stage resumes here
    losses = train_idm(model, data, idm_optimisation(c.idm.steps, c.idm.lr), c.idm.batch, training_seed(c),
                       log=ctx.logger.info, track=ctx.tracker.writer("idm"), device=ctx.device, state_path=state_path,
                       degraded=degraded)
    model_hash = save_checkpoint(ctx.out_dir / "idm.pt", "idm", asdict(model.cfg), model.state_dict(),
                                 {"vision_hash": pre.vision_hash, "horizon": c.idm.horizon})
    loss_curves({"idm": losses}, ctx.out_dir / "loss.png", f"idm ({c.idm.objective}, H={c.idm.horizon})")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "objective": c.idm.objective, "horizon": c.idm.horizon, "blur": c.idm.blur,
        "follow_gain": float(model.follow_gain), "train_frames": data.frames,
        "train_episodes": data.episodes, "play_episodes": play.episodes, "demo_episodes": real.episodes,
        "model_hash": model_hash, "vision_hash": pre.vision_hash, "final_loss": float(np.mean(losses[-50:])),
        **_heldout_errors(model, pre.vision, c),
    })
    state_path.unlink(missing_ok=True)  # the finished IDM supersedes the resume state


def _label_sources(ctx: StageContext, pre: Pretrain, stride: int):
    """(rows by video index, videos, count, hand paths) of `igm.pseudo_source`: the kept synthetic videos, or the
    regime's own demo videos at the synthetic videos' keyframe stride. Each row names its source task and the
    simulator seed of its first frame (`demo_seed`). The hand paths (video index -> (K, 4)) are what labels `plan`
    read, None for the others: the ones the synthetic videos were made from, the demos' recorded ones."""
    c = ctx.cfg
    demos = Demos(ctx.inputs["demos"])
    planned = c.igm.labels == PLAN
    if c.igm.pseudo_source == "real":
        rows = {r["episode_index"]: {**r, "source_task": r["task_name"], "demo_seed": int(r["seed"])}
                for r in demos.rows}
        picked = demos.regime(c.regime)
        videos = dataset_videos(demos.dataset, pre.vision, pre.vision_hash, ctx.feature_cache, picked, stride)
        paths = None
        if planned:
            states = state_action_columns(demos.dataset)[0]
            paths = {k: states[k][::stride] for k in picked}
        return rows, videos, len(picked), paths
    syn = Synthetic(ctx.inputs["synthesize"]).require_kept()
    if syn.stats["fps"] * stride != CONTROL_HZ:
        raise LabellingError(f"the synthetic videos run at {syn.stats['fps']} fps, not {CONTROL_HZ} / "
                             f"worldmodel.stride={stride}; rerun synthesize")
    paths = syn.hand_paths() if planned else None
    videos = dataset_videos(syn.dataset, pre.vision, pre.vision_hash, ctx.feature_cache, None, 1)
    return syn.replay_rows(demos.seeds), videos, syn.stats["kept"], paths


def pseudo_label(ctx: StageContext, pre: Pretrain) -> tuple[int, dict]:
    """Label every video of `igm.pseudo_source` with the IDM, actions dropped where they were real, and replay
    each video's labels open loop in the simulator. Writes `pseudo_dataset` at control rate, each keyframe held
    over `stride` steps (samples start on keyframes only, see `run_igm`): every labelled video, or with
    `igm.replay_filter` only those whose replay achieves their instruction (`pseudo_episodes`)."""
    c = ctx.cfg
    idm, _ = IDMArtifact(ctx.inputs["idm"]).load(pre.vision_hash)
    stride = c.worldmodel.stride
    rows, videos, count, hand_paths = _label_sources(ctx, pre, stride)
    log: list[LabelledVideo] = []
    label = idm_labeller(idm, stride, c.igm.labels, training_seed(c), hand_paths)
    episodes = pseudo_episodes(videos, rows, stride, label, bool(c.igm.replay_filter), log)
    n = write_dataset(episodes, ctx.out_dir / "pseudo_dataset", c.sim.image_size, repo_id="dreamfoca/pseudo",
                      overwrite=True, total=count, desc="pseudo-labelled dataset")
    if n == 0:
        raise LabellingError(f"none of the {len(log)} labelled videos replays to its instruction, so "
                             "igm.replay_filter=true leaves nothing to train on; set igm.replay_filter=null")
    return n, {"stride": stride, "idm_horizon": idm.cfg.horizon, "pseudo_source": c.igm.pseudo_source,
               "labels": c.igm.labels,
               "mean_pseudo_speed": float(np.mean([v.speed for v in log if v.kept])), "labelled_videos": len(log),
               "replay_filter": bool(c.igm.replay_filter),
               "replay_consistency": replay_summary((v.instruction, v.replay) for v in log)}


def run_igm(ctx: StageContext) -> None:
    c = ctx.cfg
    pre = Pretrain(ctx.inputs["pretrain"], ctx.device)
    inputs = PolicyInputs(pre.vision, pre.vision_hash, ctx.feature_cache)
    n, label_info = pseudo_label(ctx, pre)
    # the pseudo-labelled rows hold each keyframe over `stride` control steps: a sample starts only on a keyframe,
    # so its action chunk a_c.. is the one the IDM labelled from that very frame
    pseudo = inputs.dataset(ctx.out_dir / "pseudo_dataset", sample_stride=label_info["stride"])
    demos = Demos(ctx.inputs["demos"])
    real = inputs.dataset(demos.dataset, episodes=demos.regime(c.regime))
    frac = c.igm.synthetic_fraction
    mixture = Mixture([real, pseudo], [1.0 - frac, frac])
    torch.manual_seed(training_seed(c))
    model = initial_model(PolicyConfig.for_terms(c, FM), base_policy(ctx.inputs, c.policy.init), real)
    train_and_save(ctx.out_dir, "igm", model, mixture, FM, None, c.policy.steps, c.policy.lr, c.policy.batch,
                   training_seed(c), c.policy.checkpoint_every,
                   {"stage": "igm", "regime": c.regime, "init": c.policy.init, "vision_hash": pre.vision_hash,
                    "pseudo_episodes": n, "synthetic_fraction": frac, **label_info},
                   ctx.logger, ctx.tracker.writer("policy"), device=ctx.device)


register(Rule(
    name="idm", run=run_idm, needs=("pretrain", "play", "demos"), version="2",
    doc="inverse dynamics model (frames t, t+H -> a_t..a_{t+H-1}) on play + the regime's demos, held-out error",
    keys=("seed", "train_seed", "regime", *IDMConfig.keys(), "sim.image_size", "sim.max_steps", "idm.steps",
          "idm.batch", "idm.lr", "idm.blur", "idm.heldout_per_task", "worldmodel.heldout_seed_start",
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
    keys=("seed", "train_seed", "regime", "sim.image_size", *PolicyConfig.keys(), "policy.batch", "policy.lr",
          "policy.steps", "policy.init", "igm.synthetic_fraction", "igm.pseudo_source", "igm.replay_filter",
          "igm.labels", "worldmodel.stride"),
    runtime_keys=("policy.checkpoint_every",), outputs=("policy.pt", "metrics.json", "loss.png", "pseudo_dataset"),
    distributed=True))
