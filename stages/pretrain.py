"""Stage `pretrain`: the frozen vision encoder V (+ decoder) and the base video model, on play data only."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from dreamfoca.artifacts import Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import episode_slices, load_video_frames
from dreamfoca.data.lerobot_io import IMAGE_KEY, open_dataset
from dreamfoca.eval.plots import loss_curves
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import ALL_TASKS
from dreamfoca.vision.encoder import VisionConfig, save_vision, to_tensor, to_uint8
from dreamfoca.vision.train import reconstruction_psnr, train_vision
from dreamfoca.worldmodel.checkpoint import save_video_model
from dreamfoca.worldmodel.data import encoded_dataset, latent_episodes, state_action_columns, suite_prompts
from dreamfoca.worldmodel.grounding import CHANNELS, goal_maps
from dreamfoca.worldmodel.model import VideoModel, VideoModelConfig
from dreamfoca.worldmodel.train import train_video_model, validation_loss


def heldout_split(n_episodes: int) -> tuple[list[int], list[int]]:
    """Every tenth episode is held out from both V and the base video model, for their metrics."""
    val = [i for i in range(n_episodes) if i % 10 == 9] or [n_episodes - 1]
    return [i for i in range(n_episodes) if i not in val] or val, val


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    torch.manual_seed(c.seed)
    play = Suite(ctx.inputs["play"])
    ds = open_dataset(play.dataset, required=[IMAGE_KEY.format(cam) for cam in CAMERAS] + ["action"],
                      check_videos=False)
    slices = episode_slices(ds)
    train_eps, val_eps = heldout_split(len(slices))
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

    latents = encoded_dataset(play.dataset, vision, vision_hash, ctx.feature_cache)
    states, actions = state_action_columns(play.dataset)
    prompts = suite_prompts(play.rows, states, actions)
    w = c.worldmodel
    grounded = bool(w.base_grounding)
    model = VideoModel(VideoModelConfig.from_cfg(c, grounding_channels=CHANNELS if grounded else 0))
    maps = None
    if grounded:  # each episode's first-frame maps of its task's declared sub-goals (as fine-tuning builds them)
        grid = latents[0].shape[-1]
        maps = {i: goal_maps({cam: frames[cam][s.start] for cam in CAMERAS},
                             ALL_TASKS[play.rows[i]["task_name"]].subgoals, grid) for i, s in enumerate(slices)}
    m_losses = train_video_model(model, latent_episodes(latents, prompts, train_eps, maps), steps=w.pretrain_steps,
                                 batch=w.batch, lr=w.pretrain_lr, seed=c.seed, log=ctx.logger.info,
                                 desc="base video model", track=ctx.tracker.writer("video_base"), device=ctx.device,
                                 state_path=ctx.out_dir / "video_base_state.pt")
    val = validation_loss(model, latent_episodes(latents, prompts, val_eps, maps))
    video_hash = save_video_model(ctx.out_dir / "video_base.pt", model, extra={"vision_hash": vision_hash})
    loss_curves({"V autoencoder": v_losses}, ctx.out_dir / "vision_loss.png", "pretrain: V")
    loss_curves({"base video model": m_losses}, ctx.out_dir / "video_loss.png", "pretrain: video model")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "vision_hash": vision_hash, "video_base_hash": video_hash,
        "vision_recon_psnr_heldout": psnr, "vision_final_loss": float(np.mean(v_losses[-50:])),
        "video_base_val_loss": val, "video_base_final_train_loss": float(np.mean(m_losses[-50:])),
        "train_episodes": len(train_eps), "heldout_episodes": len(val_eps), "frames": int(len(train_frames)),
    })
    for state in ("vision_state.pt", "video_base_state.pt"):  # the saved models supersede the resume states
        (ctx.out_dir / state).unlink(missing_ok=True)


register(Rule(
    name="pretrain", run=run, needs=("play",), version="3",
    doc="frozen vision encoder V (+ decoder) and the base video model, trained on play data",
    keys=("seed", *VisionConfig.keys(), "vision.steps", "vision.batch", "vision.lr", *VideoModelConfig.keys(),
          "worldmodel.batch", "worldmodel.pretrain_steps", "worldmodel.pretrain_lr", "worldmodel.base_grounding"),
    outputs=("vision.pt", "video_base.pt", "metrics.json", "recon.png", "vision_loss.png", "video_loss.png"),
))
