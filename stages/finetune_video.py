"""Stage `finetune_video`: adapt the base video model to the regime's few demos (full or LoRA), with metrics.

Held-out metrics use fresh expert episodes from a seed range disjoint from every demo, play and evaluation
seed, conditioned on their real first frame and prompt: PSNR / SSIM per horizon and PSNR on moving pixels for
the fine-tuned model, the base model before fine-tuning, and the copy-first-frame baseline. The sampling keys
(`measure_keys`) change those figures but not the weights: a run that differs from a finished one in them alone
takes that run's `video.pt` and training record (`training.json`) and measures them anew.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import torch
from PIL import Image

from dreamfoca.artifacts import Annotations, ArtifactError, Demos, FinetunedVideo, Pretrain, PretrainVideo, Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.eval.plots import loss_curves, metric_lines
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.env import CONTROL_HZ
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.vision.encoder import FrozenVision
from dreamfoca.worldmodel.checkpoint import save_video_model
from dreamfoca.worldmodel.critic import Critic
from dreamfoca.worldmodel.data import demo_episodes, scene_episodes, suite_episodes
from dreamfoca.worldmodel.evaluation import (
    SWAP_MAX_KEYFRAMES,
    evaluate_heldout,
    heldout_latents,
    swap_test,
    track_hand_height_error,
    track_located,
)
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import Sampling, VideoModel, with_grounding, with_track
from dreamfoca.worldmodel.train import LatentEpisode, train_video_model, validation_loss


def train(ctx: StageContext, base: VideoModel, train_eps: list[LatentEpisode], rows: list[dict],
          regime: list[int], vision: FrozenVision, vision_hash: str) -> tuple[VideoModel, dict]:
    """The adapted base fine-tuned on the regime's demos (and the play episodes of their scenes where the
    config asks), with the record of its training: the loss per step, the loss before, the trainable count."""
    c = ctx.cfg
    w = c.worldmodel
    play_eps = None
    if w.finetune_play_share or w.track_play:  # the base's play episodes in the regime's scenes, V features, maps
        play = Suite(PretrainVideo(ctx.inputs["pretrain_video"]).upstream("play"))
        scenes = {TARGET_TASKS[rows[i]["task_name"]].scene for i in regime}
        chosen = scene_episodes(play.rows, scenes)
        if not chosen:
            raise ArtifactError(f"{play.root} has no play episode in the regime's scenes ({', '.join(sorted(scenes))})"
                                f"; set play.tasks=multitask")
        play_eps = suite_episodes(play.dataset, play.rows, vision, vision_hash, ctx.feature_cache, w.grounding,
                                  chosen, tracked=bool(w.track), hand=bool(w.track_hand), motion=bool(w.track_motion))
        ctx.logger.info(f"fine-tuning on {len(regime)} demos and {len(play_eps)} play episodes of their scenes ("
                        + (f"{w.finetune_play_share:.0%} of each minibatch" if w.finetune_play_share else
                           "the track regressor's alone") + ")")

    # a base pretrained with grounding (worldmodel.base_grounding) reads the maps already
    model = with_grounding(base, CHANNELS) if w.grounding and not base.cfg.grounding_channels else copy.deepcopy(base)
    if w.track:
        model = with_track(model, hand=bool(w.track_hand), motion=bool(w.track_motion),
                           hand_delta=bool(w.track_hand_delta), motion_dropout=w.track_motion_dropout or 0.0,
                           wrist_prior=bool(w.track_wrist_prior))
    if w.variant == "lora":
        model.add_lora(w.lora_rank)
        model.cfg = replace(model.cfg, lora_rank=w.lora_rank)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    before = validation_loss(model, train_eps)
    losses = train_video_model(model, train_eps, steps=w.finetune_steps, batch=w.batch, lr=w.finetune_lr,
                               seed=c.seed, log=ctx.logger.info, desc=f"finetune video ({w.variant})",
                               track=ctx.tracker.writer("video_finetune"), device=ctx.device,
                               state_path=ctx.out_dir / "train_state.pt",  # a killed stage resumes here
                               motion_weight=w.motion_weight or 0.0,
                               extra=play_eps if w.finetune_play_share else None,
                               extra_share=w.finetune_play_share or 0.0,
                               track_extra=play_eps if w.track_play else None, precision=w.precision)
    return model, {"losses": losses, "train_loss_before": before, "trainable_params": trainable,
                   "play_episodes": len(play_eps or [])}


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    w = c.worldmodel
    torch.manual_seed(c.seed)
    pre = Pretrain(ctx.inputs["pretrain"], ctx.device)
    vision, vision_hash = pre.vision, pre.vision_hash
    base = PretrainVideo(ctx.inputs["pretrain_video"]).load(vision_hash)
    demos = Demos(ctx.inputs["demos"])
    regime = demos.regime(c.regime)
    rows = Annotations(ctx.inputs["annotate"]).rows
    train_eps = demo_episodes(demos.dataset, rows, regime, vision, vision_hash, ctx.feature_cache, w.grounding,
                              bool(w.track), bool(w.track_hand), bool(w.track_motion))
    if ctx.trained is not None and (ctx.trained / "training.json").exists():
        # a run that differs from this one in sampling keys alone (Rule.measure_keys) trained this very model
        ctx.logger.info(f"taking the weights of {ctx.trained}: it trained this model and only samples otherwise")
        trained = FinetunedVideo(ctx.trained)
        model, training = trained.load(vision_hash, w.stride)[0].to(ctx.device), trained.json("training.json")
    else:
        model, training = train(ctx, base, train_eps, rows, regime, vision, vision_hash)
    model_hash = save_video_model(ctx.out_dir / "video.pt", model,
                                  extra={"vision_hash": vision_hash, "regime": c.regime, "variant": w.variant})
    write_json_atomic(ctx.out_dir / "training.json", training)

    tasks = sorted({rows[i]["task_name"] for i in regime}, key=list(TARGET_TASKS).index)
    held = heldout_episodes(tasks, w.heldout_per_task, w.heldout_seed_start, c.sim.image_size, c.sim.max_steps)
    held_latent = heldout_latents(held, vision, bool(w.track_hand), bool(w.track_motion))
    sampling = Sampling.from_cfg(c)
    summary, previews = evaluate_heldout({"finetuned": model, "base": base}, vision, held, w.eval_keyframes,
                                         w.stride, sampling, c.seed)
    critic = Critic(Critic.calibrate([ep.latents for ep in train_eps], w.stride))
    swap = {name: swap_test(m, vision, held, critic, SWAP_MAX_KEYFRAMES, w.stride, sampling, c.seed)
            for name, m in (("finetuned", model), ("base", base))}
    horizon_s = [round((k + 1) * w.stride / CONTROL_HZ, 2) for k in range(w.eval_keyframes)]
    metric_lines({n: s["psnr_moving"] for n, s in summary.items()}, horizon_s, ctx.out_dir / "psnr_moving.png",
                 "PSNR on moving pixels (dB)", "held-out episodes, agentview + wrist")
    loss_curves({"finetune": training["losses"]}, ctx.out_dir / "loss.png",
                f"finetune_video ({w.variant}, regime {c.regime})")
    order = ["real", "finetuned", "base", "copy_first_frame"]
    sheet = np.concatenate([np.concatenate(list(previews[n]), axis=1) for n in order if n in previews], axis=0)
    Image.fromarray(sheet).resize((sheet.shape[1] * 2, sheet.shape[0] * 2), Image.NEAREST).save(
        ctx.out_dir / "heldout_preview.png")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "regime": c.regime, "variant": w.variant, "train_episodes": len(regime),
        "trainable_params": training["trainable_params"], "play_episodes": training["play_episodes"],
        "play_share": w.finetune_play_share or 0.0, "track_play": bool(w.track_play),
        "model_hash": model_hash, "vision_hash": vision_hash, "grounding": bool(w.grounding),
        "track": bool(w.track), **({"heldout_track_located": track_located(model, held_latent)} if w.track else {}),
        **({"heldout_track_hand_height_error_cm": track_hand_height_error(model, held_latent)} if w.track_hand
           else {}),
        "train_loss_before": training["train_loss_before"], "train_loss_after": validation_loss(model, train_eps),
        "heldout_val_loss": {"finetuned": validation_loss(model, held_latent),
                             "base": validation_loss(base, held_latent)},
        "heldout_episodes": len(held), "horizon_s": horizon_s, "heldout": summary,
        "preview_rows": [n for n in order if n in previews], "swap_test": swap,
    })
    (ctx.out_dir / "train_state.pt").unlink(missing_ok=True)  # video.pt supersedes the resume state


# the held-out figures and the swap test sample the model; a new sampling setting re-measures the same weights
_SAMPLING_KEYS = (*Sampling.keys(), "worldmodel.heldout_per_task", "worldmodel.heldout_seed_start",
                  "worldmodel.eval_keyframes")

register(Rule(
    name="finetune_video", run=run, needs=("pretrain", "pretrain_video", "demos", "annotate"), version="3",
    doc="fine-tune the base video model on the regime's demos (full or LoRA) with held-out video metrics",
    keys=("seed", "regime", "sim.image_size", "sim.max_steps", "worldmodel.variant", "worldmodel.lora_rank",
          "worldmodel.grounding", "worldmodel.track", "worldmodel.track_hand", "worldmodel.track_motion",
          "worldmodel.track_hand_delta", "worldmodel.track_wrist_prior", "worldmodel.track_motion_dropout",
          "worldmodel.track_play",
          "worldmodel.motion_weight",
          "worldmodel.finetune_play_share", "worldmodel.finetune_steps", "worldmodel.finetune_lr", "worldmodel.batch",
          "worldmodel.precision",
          "worldmodel.stride", *_SAMPLING_KEYS),
    outputs=("video.pt", "metrics.json", "loss.png", "psnr_moving.png", "heldout_preview.png"),
    measure_keys=_SAMPLING_KEYS,
))
