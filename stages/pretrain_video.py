"""Stage `pretrain_video`: the base video model in V's latent space, on play data only.

Its own stage so that a change to the video model leaves V, and every policy keyed on V, where it is.
"""

from __future__ import annotations

import numpy as np
import torch

from dreamfoca.artifacts import Pretrain, Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import pretrain_heldout
from dreamfoca.eval.plots import loss_curves
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.worldmodel.checkpoint import save_video_model
from dreamfoca.worldmodel.data import suite_episodes
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import VideoModel, VideoModelConfig
from dreamfoca.worldmodel.train import train_video_model, validation_loss


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    w = c.worldmodel
    torch.manual_seed(c.seed)
    pre, play = Pretrain(ctx.inputs["pretrain"], ctx.device), Suite(ctx.inputs["play"])
    grounded = bool(w.base_grounding)
    episodes = suite_episodes(play.dataset, play.rows, pre.vision, pre.vision_hash, ctx.feature_cache, grounded)
    train_eps, val_eps = pretrain_heldout(len(episodes))  # V's held-out episodes
    model = VideoModel(VideoModelConfig.from_cfg(c, grounding_channels=CHANNELS if grounded else 0))
    losses = train_video_model(model, [episodes[i] for i in train_eps], steps=w.pretrain_steps,
                               batch=w.batch, lr=w.pretrain_lr, seed=c.seed, log=ctx.logger.info,
                               desc="base video model", track=ctx.tracker.writer("video_base"), device=ctx.device,
                               state_path=ctx.out_dir / "train_state.pt",  # a killed stage resumes here
                               motion_weight=w.base_motion_weight or 0.0, precision=w.precision)
    video_hash = save_video_model(ctx.out_dir / "video_base.pt", model, extra={"vision_hash": pre.vision_hash})
    loss_curves({"base video model": losses}, ctx.out_dir / "loss.png", "pretrain_video: base video model")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "model_hash": video_hash, "vision_hash": pre.vision_hash,
        "val_loss": validation_loss(model, [episodes[i] for i in val_eps]),
        "final_train_loss": float(np.mean(losses[-50:])),
        "train_episodes": len(train_eps), "heldout_episodes": len(val_eps),
    })
    (ctx.out_dir / "train_state.pt").unlink(missing_ok=True)  # video_base.pt supersedes the resume state


register(Rule(
    name="pretrain_video", run=run, needs=("pretrain", "play"), version="1",
    doc="the base video model in V's latent space, trained on play data",
    keys=("seed", *VideoModelConfig.keys(), "worldmodel.batch", "worldmodel.pretrain_steps",
          "worldmodel.pretrain_lr", "worldmodel.base_grounding", "worldmodel.base_motion_weight",
          "worldmodel.precision"),
    outputs=("video_base.pt", "metrics.json", "loss.png"),
))
