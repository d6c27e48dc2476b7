"""Stage `pretrain`: the frozen vision encoder V (+ decoder), on play data only."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from dreamfoca.artifacts import Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import episode_slices, load_video_frames, pretrain_heldout
from dreamfoca.data.lerobot_io import IMAGE_KEY, open_dataset
from dreamfoca.eval.plots import loss_curves
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.env import CAMERAS
from dreamfoca.vision.encoder import VisionConfig, save_vision, to_tensor, to_uint8
from dreamfoca.vision.train import reconstruction_psnr, train_vision


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    torch.manual_seed(c.seed)
    play = Suite(ctx.inputs["play"])
    ds = open_dataset(play.dataset, required=[IMAGE_KEY.format(cam) for cam in CAMERAS] + ["action"],
                      check_videos=False)
    slices = episode_slices(ds)
    train_eps, val_eps = pretrain_heldout(len(slices))
    frames = {cam: load_video_frames(ds, IMAGE_KEY.format(cam)) for cam in CAMERAS}
    pick = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in train_eps])
    held = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in val_eps])
    train_frames = np.concatenate([frames[cam][pick] for cam in CAMERAS])
    vision, v_losses = train_vision(train_frames, VisionConfig.from_cfg(c), steps=c.vision.steps,
                                    batch=c.vision.batch, lr=c.vision.lr, seed=c.seed, log=ctx.logger.info,
                                    track=ctx.tracker.writer("vision"), device=ctx.device,
                                    state_path=ctx.out_dir / "vision_state.pt")  # a killed stage resumes here
    vision_hash = save_vision(ctx.out_dir / "vision.pt", vision)
    psnr = {cam: reconstruction_psnr(vision, frames[cam][held]) for cam in CAMERAS}
    sample = np.concatenate([frames[cam][held[:: max(1, len(held) // 6)][:6]] for cam in CAMERAS])
    recon = to_uint8(vision.decode(vision.encode(to_tensor(sample))))
    Image.fromarray(np.concatenate([np.concatenate(list(sample), 1), np.concatenate(list(recon), 1)], 0)).resize(
        (sample.shape[0] * 128, 256), Image.NEAREST).save(ctx.out_dir / "recon.png")
    loss_curves({"V autoencoder": v_losses}, ctx.out_dir / "vision_loss.png", "pretrain: V")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "vision_hash": vision_hash, "vision_recon_psnr_heldout": psnr,
        "vision_final_loss": float(np.mean(v_losses[-50:])),
        "train_episodes": len(train_eps), "heldout_episodes": len(val_eps), "frames": int(len(train_frames)),
    })
    (ctx.out_dir / "vision_state.pt").unlink(missing_ok=True)  # vision.pt supersedes the resume state


register(Rule(
    name="pretrain", run=run, needs=("play",), version="4",
    doc="frozen vision encoder V (+ decoder), trained on play data",
    keys=("seed", *VisionConfig.keys(), "vision.steps", "vision.batch", "vision.lr"),
    outputs=("vision.pt", "metrics.json", "recon.png", "vision_loss.png"),
))
