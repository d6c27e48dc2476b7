"""Stage `finetune_video`: adapt the base video model to the regime's few demos (full or LoRA), with metrics.

Held-out metrics use fresh expert episodes from a seed range disjoint from every demo, play and evaluation
seed, conditioned on their real first frame and prompt: PSNR / SSIM per horizon and PSNR on moving pixels for
the fine-tuned model, the base model before fine-tuning, and the copy-first-frame baseline.
"""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import torch
from PIL import Image

from dreamfoca.annotate.caption import conditioning_prompt, training_prompt
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.data.recording import record_episode
from dreamfoca.eval.plots import loss_curves, metric_lines
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ, TabletopEnv
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS
from dreamfoca.vision.encoder import CheckpointError, FrozenVision, load_vision, to_tensor, to_uint8
from dreamfoca.worldmodel.checkpoint import load_video_model, save_video_model
from dreamfoca.worldmodel.critic import Critic
from dreamfoca.worldmodel.data import encoded_dataset, first_frames, latent_episodes, read_rows
from dreamfoca.worldmodel.grounding import CHANNELS, instruction_maps
from dreamfoca.worldmodel.metrics import horizon_metrics
from dreamfoca.worldmodel.model import VideoModel, with_grounding
from dreamfoca.worldmodel.train import rollout, train_video_model, validation_loss


def load_pretrained(pretrain_dir) -> tuple[FrozenVision, str, VideoModel]:
    vision = load_vision(pretrain_dir / "vision.pt")
    vision_hash = json.loads((pretrain_dir / "metrics.json").read_text())["vision_hash"]
    base, extra = load_video_model(pretrain_dir / "video_base.pt")
    if extra.get("vision_hash") != vision_hash:
        raise CheckpointError(f"video_base.pt in {pretrain_dir} was trained on another V ({extra.get('vision_hash')} "
                              f"vs {vision_hash}); rerun stage=pretrain force=true")
    return vision, vision_hash, base


def episode_maps(ep, instruction: str, grid: int) -> torch.Tensor:
    """Grounding maps of a recorded episode's first frame for `instruction` (its own or another)."""
    return instruction_maps({c: ep.images[c][0] for c in CAMERAS}, instruction,
                            SCENES[TARGET_TASKS[ep.task_name].scene], grid)


def heldout_episodes(task_names: list[str], n: int, seed_start: int, image_size: int, max_steps: int):
    annotator = GroundedAnnotator()
    out = []
    for name in task_names:
        env = TabletopEnv(name, image_size=image_size, max_steps=max_steps)
        for seed in range(seed_start, seed_start + n):
            ep = record_episode(env, seed)
            sections = annotator.annotate(TARGET_TASKS[name], seed, ep.state, ep.action)
            out.append((ep, conditioning_prompt(ep.instruction, sections), sections))
    return out


@torch.no_grad()
def evaluate_heldout(models: dict[str, VideoModel], vision: FrozenVision, episodes, keyframes: int, stride: int,
                     steps: int, guidance: float, seed: int) -> tuple[dict, dict]:
    """Per model: metrics per horizon averaged over episodes and views; plus decoded videos of episode 0."""
    per_model: dict[str, dict[str, list[list[float]]]] = {m: {} for m in [*models, "copy_first_frame"]}
    previews: dict[str, np.ndarray] = {}
    for i, (ep, prompt, _) in enumerate(episodes):
        k = min(keyframes, (len(ep) - 1) // stride)
        if k < 1:
            continue
        idx = np.arange(k + 1) * stride
        real = torch.stack([to_tensor(ep.images[c][idx]) for c in CAMERAS], dim=1)  # (K+1, 2, 3, H, W)
        z0 = torch.stack([vision.encode(real[:1, v]) for v in range(2)], dim=1)  # (1, 2, C, h, w)
        preds = {"copy_first_frame": real[:1].expand(k + 1, -1, -1, -1, -1)}
        maps = episode_maps(ep, ep.instruction, z0.shape[-1])[None]
        for name, model in models.items():
            lat = rollout(model, z0, [prompt], keyframes=k, steps=steps, guidance=guidance, seed=seed + i,
                          grounding=maps)[0]
            decoded = torch.stack([vision.decode(lat[v]) for v in range(2)], dim=1)
            decoded[0] = real[0]  # frame 0 is the given real frame
            preds[name] = decoded
        for name, pred in preds.items():
            for v in range(2):
                m = horizon_metrics(pred[None, :, v], real[None, :, v])
                for key, values in m.items():
                    per_model[name].setdefault(key, []).append(values + [np.nan] * (keyframes - len(values)))
            if i == 0:
                previews[name] = to_uint8(pred[:, 0])
        if i == 0:
            previews["real"] = to_uint8(real[:, 0])
    summary = {name: {key: np.nanmean(np.array(v), axis=0).round(3).tolist() for key, v in mets.items()}
               for name, mets in per_model.items()}
    return summary, previews


SWAP_MAX_KEYFRAMES = 64  # the swap test rolls out whole episodes (long tasks: ~50 keyframes)


def swap_alternative(task_name: str) -> str | None:
    """Another target task in the same scene (same first frame, different instruction) for the swap test."""
    task = TARGET_TASKS[task_name]
    others = [t for t in TARGET_TASKS.values() if t.scene == task.scene and t.name != task_name]
    return others[0].instruction if others else None


@torch.no_grad()
def swap_test(model: VideoModel, vision: FrozenVision, episodes, critic: Critic, keyframes: int, stride: int,
              steps: int, guidance: float, seed: int) -> dict:
    """Same real first frame, own vs another instruction: do the videos differ and follow their own text?

    Each video is judged on both instructions; `instruction_margin` is the mean, over both videos of every
    pair, of (score on the instruction it was given - score on the other one): > 0 when the text decides."""
    own_scores, alt_scores, cross_scores, alt_cross_scores, diffs = [], [], [], [], []
    for i, (ep, prompt, sections) in enumerate(episodes):
        alt = swap_alternative(ep.task_name)
        if alt is None:
            continue
        horizon = min(keyframes, -(-(len(ep) - 1) // stride))  # the whole episode: goals are judged at its end
        scene = SCENES[TARGET_TASKS[ep.task_name].scene]
        real0 = torch.stack([to_tensor(ep.images[c][:1]) for c in CAMERAS], dim=1)
        z0 = torch.stack([vision.encode(real0[:, v]) for v in range(2)], dim=1)
        videos = {}
        for name, instruction in (("own", ep.instruction), ("alt", alt)):
            text = prompt if name == "own" else conditioning_prompt(alt, sections)
            maps = episode_maps(ep, instruction, z0.shape[-1])[None]
            lat = rollout(model, z0, [text], keyframes=horizon, steps=steps, guidance=guidance, seed=seed + i,
                          grounding=maps)[0]
            videos[name] = to_uint8(vision.decode(lat[0]))
        own_scores.append(critic.instruction_score(videos["own"], ep.instruction, scene))
        alt_scores.append(critic.instruction_score(videos["alt"], alt, scene))
        cross_scores.append(critic.instruction_score(videos["own"], alt, scene))
        alt_cross_scores.append(critic.instruction_score(videos["alt"], ep.instruction, scene))
        diffs.append(float(np.abs(videos["own"][-1].astype(float) - videos["alt"][-1].astype(float)).mean()))
    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    margins = [o - c for o, c in zip(own_scores, cross_scores, strict=True)] + \
              [a - c for a, c in zip(alt_scores, alt_cross_scores, strict=True)]
    return {"pairs": len(own_scores), "own_instruction_score": mean(own_scores),
            "swapped_instruction_score": mean(alt_scores), "own_video_on_swapped_instruction": mean(cross_scores),
            "swapped_video_on_own_instruction": mean(alt_cross_scores), "instruction_margin": mean(margins),
            "final_frame_mean_abs_diff": mean(diffs)}


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    w = c.worldmodel
    torch.manual_seed(c.seed)
    vision, vision_hash, base = load_pretrained(ctx.inputs["pretrain"])
    demos, annotate = ctx.inputs["demos"], ctx.inputs["annotate"]
    regime = json.loads((demos / "regimes.json").read_text())["regimes"][str(c.regime)]
    rows = {r["episode_index"]: r for r in read_rows(annotate / "annotations.jsonl")}
    latents = encoded_dataset(demos / "dataset", vision, vision_hash, ctx.out_dir.parents[1] / "_cache" / "features")
    prompts = [training_prompt(rows[i]) for i in range(len(latents))]
    grid = latents[0].shape[-1]
    maps = None
    if w.grounding:
        firsts = first_frames(demos / "dataset", regime)
        maps = {i: instruction_maps(firsts[i], rows[i]["task"], SCENES[TARGET_TASKS[rows[i]["task_name"]].scene],
                                    grid) for i in regime}
    train_eps = latent_episodes(latents, prompts, regime, maps)

    model = with_grounding(base, CHANNELS) if w.grounding else copy.deepcopy(base)
    if w.variant == "lora":
        model.add_lora(w.lora_rank)
        model.cfg = replace(model.cfg, lora_rank=w.lora_rank)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    before = validation_loss(model, train_eps)
    losses = train_video_model(model, train_eps, steps=w.finetune_steps, batch=w.batch, lr=w.finetune_lr,
                               seed=c.seed, log=ctx.logger.info, desc=f"finetune video ({w.variant})",
                               track=ctx.tracker.writer("video_finetune"))
    model_hash = save_video_model(ctx.out_dir / "video.pt", model,
                                  extra={"vision_hash": vision_hash, "regime": c.regime, "variant": w.variant})

    tasks = sorted({rows[i]["task_name"] for i in regime}, key=list(TARGET_TASKS).index)
    held = heldout_episodes(tasks, w.heldout_per_task, w.heldout_seed_start, c.sim.image_size, c.sim.max_steps)
    held_latent = [latent_episodes([torch.stack([vision.encode_uint8(ep.images[cam]) for cam in CAMERAS], 1)],
                                   [p], None, {0: episode_maps(ep, ep.instruction, grid)})[0] for ep, p, _ in held]
    summary, previews = evaluate_heldout({"finetuned": model, "base": base}, vision, held, w.eval_keyframes,
                                         w.stride, w.sample_steps, w.guidance, c.seed)
    critic = Critic(Critic.calibrate([latents[i] for i in regime], w.stride))
    swap = {name: swap_test(m, vision, held, critic, SWAP_MAX_KEYFRAMES, w.stride, w.sample_steps, w.guidance,
                            c.seed) for name, m in (("finetuned", model), ("base", base))}
    horizon_s = [round((k + 1) * w.stride / CONTROL_HZ, 2) for k in range(w.eval_keyframes)]
    metric_lines({n: s["psnr_moving"] for n, s in summary.items()}, horizon_s, ctx.out_dir / "psnr_moving.png",
                 "PSNR on moving pixels (dB)", "held-out episodes, agentview + wrist")
    loss_curves({"finetune": losses}, ctx.out_dir / "loss.png", f"finetune_video ({w.variant}, regime {c.regime})")
    order = ["real", "finetuned", "base", "copy_first_frame"]
    sheet = np.concatenate([np.concatenate(list(previews[n]), axis=1) for n in order if n in previews], axis=0)
    Image.fromarray(sheet).resize((sheet.shape[1] * 2, sheet.shape[0] * 2), Image.NEAREST).save(
        ctx.out_dir / "heldout_preview.png")
    write_json_atomic(ctx.out_dir / "metrics.json", {
        "regime": c.regime, "variant": w.variant, "train_episodes": len(regime), "trainable_params": trainable,
        "model_hash": model_hash, "vision_hash": vision_hash, "grounding": bool(w.grounding),
        "train_loss_before": before, "train_loss_after": validation_loss(model, train_eps),
        "heldout_val_loss": {"finetuned": validation_loss(model, held_latent),
                             "base": validation_loss(base, held_latent)},
        "heldout_episodes": len(held), "horizon_s": horizon_s, "heldout": summary,
        "preview_rows": [n for n in order if n in previews], "swap_test": swap,
    })


register(Rule(
    name="finetune_video", run=run, needs=("pretrain", "demos", "annotate"), version="3",
    doc="fine-tune the base video model on the regime's demos (full or LoRA) with held-out video metrics",
    keys=("seed", "regime", "sim.image_size", "sim.max_steps", "worldmodel.variant", "worldmodel.lora_rank",
          "worldmodel.grounding",
          "worldmodel.finetune_steps", "worldmodel.finetune_lr", "worldmodel.batch", "worldmodel.stride",
          "worldmodel.sample_steps", "worldmodel.guidance", "worldmodel.heldout_per_task",
          "worldmodel.heldout_seed_start", "worldmodel.eval_keyframes"),
    outputs=("video.pt", "metrics.json", "loss.png", "psnr_moving.png", "heldout_preview.png"),
))
