"""Video-model speed on this machine: generated frames/s (both views, decoded to pixels) and training step time.

    python bench/synth_speed.py [--batch 32] [--keyframes 24] [--guidance 1.5] [--track-guidance 2]
        [--pretrain-dir outputs/pretrain/<hash> --video-dir outputs/pretrain_video/<hash>] [--out result.json]

Speed does not depend on the weights, so by default it times a freshly built model of the default config;
pass the `pretrain` and `pretrain_video` stage dirs to time the trained V and base model instead, or a
`finetune_video` stage dir as --video-dir to time a fine-tuned model (its grounding maps and gripper track
inputs made up; the training step is the fine-tuning objective, track regressor included). `--track-guidance`
times a tracked model with that weight on its track as well (`worldmodel.track_guidance`: one more branch); the
fresh model then has the architecture a tracked fine-tuning builds (grounding maps and a gripper track).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dreamfoca.artifacts import FinetunedVideo, Pretrain, PretrainVideo
from dreamfoca.atomic import write_json_atomic
from dreamfoca.pipeline.config import load_config
from dreamfoca.vision.encoder import FrozenVision, VisionConfig
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import Sampling, VideoModel, VideoModelConfig, with_grounding, with_track
from dreamfoca.worldmodel.track import MOTION_DIMS, track_dims
from dreamfoca.worldmodel.train import LatentEpisode, make_batch, rollout, video_objective


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--keyframes", type=int, default=24)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--guidance", type=float, nargs="+", default=[1.0, 1.5])
    ap.add_argument("--track-guidance", type=float, help="also weigh a tracked model's track (a third branch)")
    ap.add_argument("--noise", type=float, default=0.0, help="stochastic steps' share of fresh noise "
                    "(worldmodel.sample_noise; 0: Euler steps)")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pretrain-dir", default="", help="a pretrain stage dir (V)")
    ap.add_argument("--video-dir", default="", help="a pretrain_video stage dir (the base video model), or a "
                    "finetune_video one (a fine-tuned model)")
    ap.add_argument("--out", default="", help="also write the result here (JSON)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if bool(args.pretrain_dir) != bool(args.video_dir):
        raise SystemExit("--pretrain-dir and --video-dir go together (V and the base model trained on it)")
    if args.pretrain_dir:
        pre = Pretrain(Path(args.pretrain_dir))
        video = Path(args.video_dir)
        vision = pre.vision
        if (video / "video.pt").exists():  # finetune_video's model (pretrain_video writes video_base.pt)
            model = FinetunedVideo(video).load(pre.vision_hash, load_config({})[0].worldmodel.stride)[0]
        else:
            model = PretrainVideo(video).load(pre.vision_hash)
    else:
        cfg, _ = load_config({})  # default.yaml's sizes, random weights
        vision = FrozenVision(VisionConfig.from_cfg(cfg)).eval()
        model = VideoModel(VideoModelConfig.from_cfg(cfg)).eval()
        if args.track_guidance is not None:  # as `finetune_video` adapts a base with worldmodel.track
            model = with_track(with_grounding(model, CHANNELS)).eval()
    cfg = model.cfg
    z0 = torch.randn(args.batch, 2, cfg.latent_channels, cfg.grid, cfg.grid)
    prompts = ["put the red cube on the plate. Setting: a table"] * args.batch
    g_ch = cfg.grounding_channels
    maps = torch.rand(args.batch, 2, g_ch, cfg.grid, cfg.grid) if g_ch else None
    gripper = torch.rand(args.batch, track_dims(cfg.hand)) if cfg.track else None
    motion = torch.ones(args.batch, MOTION_DIMS) if cfg.motion else None  # features are about 1 (MOTION_SCALE)
    result: dict = {"batch": args.batch, "keyframes": args.keyframes, "euler_steps": args.steps,
                    "threads": args.threads, "hidden": cfg.hidden, "K": cfg.keyframes,
                    "grounding_channels": g_ch, "track": cfg.track, "track_guidance": args.track_guidance,
                    "noise": args.noise}
    rollout(model, z0[:2], prompts[:2], keyframes=cfg.keyframes, sampling=Sampling.euler(2),  # warm-up
            grounding=None if maps is None else maps[:2], gripper=None if gripper is None else gripper[:2],
            motion=None if motion is None else motion[:2])
    for g in args.guidance:
        start = time.perf_counter()
        sampling = Sampling(steps=args.steps, guidance=g, track_guidance=args.track_guidance, noise=args.noise)
        lat = rollout(model, z0, prompts, keyframes=args.keyframes, sampling=sampling, grounding=maps,
                      gripper=gripper, motion=motion)
        gen_s = time.perf_counter() - start
        start = time.perf_counter()
        for v in range(2):
            vision.decode(lat[:, v].reshape(-1, *lat.shape[3:]))
        dec_s = time.perf_counter() - start
        frames = args.batch * args.keyframes * 2
        result[f"guidance_{g}"] = {"frames_per_s": round(frames / (gen_s + dec_s), 1),
                                   "latent_frames_per_s": round(frames / gen_s, 1), "decode_s": round(dec_s, 2)}
    episodes = [LatentEpisode(torch.randn(50, 2, cfg.latent_channels, cfg.grid, cfg.grid), "put the red cube",
                              None if maps is None else maps[0],
                              torch.rand(50, track_dims(cfg.hand)) if cfg.track else None,
                              None if motion is None else motion[0])
                for _ in range(8)]
    rng = np.random.default_rng(0)
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    times = []
    for i in range(12):
        start = time.perf_counter()
        loss, _ = video_objective(model, make_batch(episodes, model, args.train_batch, rng))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - start)
    result["train_step_s"] = round(float(np.median(times)), 4)
    print(json.dumps(result, indent=2))
    if args.out:
        write_json_atomic(Path(args.out), result)


if __name__ == "__main__":
    main()
