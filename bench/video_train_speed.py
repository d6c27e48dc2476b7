"""The video model's training step in float32 vs bfloat16 autocast (`worldmodel.precision`), in one run, interleaved.

    python bench/video_train_speed.py [--rounds 8] [--steps 4] [--threads 2] [--out F] [key=value ...]

The model is the fine-tuned one of the config (V's latent shape, grounding maps, and with `worldmodel.track`
the gripper-track regressor with its track-only play samples when `worldmodel.track_play`, the hand's states in
the track with `worldmodel.track_hand` (read as changes with `track_hand_delta`) and the described motion with
`worldmodel.track_motion`), trained by the
training loop's own objective and step (`video_objective` under `fit`'s autocast, gradient clipping, AdamW) on
random latents (step time does not depend on their values). Each round steps every precision `--steps` steps
from the same weights, so machine noise hits them alike; the figure is the median over rounds of each round's
bf16 / float32 step-time ratio. It also reports both precisions' losses on the same fixed batches after the
same warm-up training, to show bf16 learns the same objective.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path

import _bench
import numpy as np
import torch

from dreamfoca.annotate.motion import MOTION_DIMS
from dreamfoca.atomic import write_json_atomic
from dreamfoca.training import Optimisation, autocast, gradient_step, make_optimizer
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import VideoModel, VideoModelConfig
from dreamfoca.worldmodel.track import track_dims
from dreamfoca.worldmodel.train import LatentEpisode, make_batch, video_objective


def episodes(cfg: VideoModelConfig, n: int, length: int = 60) -> list[LatentEpisode]:
    """`n` random episodes with what `cfg`'s model reads: grounding maps, a track of its width, a motion."""
    g = torch.Generator().manual_seed(0)
    c, grid = cfg.latent_channels, cfg.grid
    return [LatentEpisode(torch.randn(length, 2, c, grid, grid, generator=g), f"put the cube {i % 5} on the plate",
                          torch.rand(2, cfg.grounding_channels, grid, grid, generator=g)
                          if cfg.grounding_channels else None,
                          torch.rand(length, track_dims(cfg.hand), generator=g) if cfg.track else None,
                          torch.rand(MOTION_DIMS, generator=g) if cfg.motion else None) for i in range(n)]


class Stepper:
    """One precision's model and optimiser, stepped a few steps at a time between the other's."""

    def __init__(self, model: VideoModel, precision: str | None, lr: float, motion_weight: float):
        self.model, self.precision, self.motion_weight = copy.deepcopy(model), precision, motion_weight
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = make_optimizer(self.params, Optimisation(steps=1, lr=lr, schedule="one_cycle", warmup=0.1,
                                                            clip=1.0, fused=False, autocast=precision))
        self.rng = np.random.default_rng(0)

    def loss(self, batch) -> torch.Tensor:
        with autocast(self.precision, "cpu"):
            return video_objective(self.model, batch, self.motion_weight)[0]

    def run(self, data: list[LatentEpisode], extra: list[LatentEpisode] | None, batch: int, steps: int) -> float:
        """Seconds per step over `steps` steps."""
        self.model.train()
        start = time.perf_counter()
        for _ in range(steps):
            b = make_batch(data, self.model, batch, self.rng, track_extra=extra)
            gradient_step(self.loss(b), self.params, self.opt, 1.0)
        return (time.perf_counter() - start) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=4, help="steps per precision per round")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("overrides", nargs="*", help="key=value config overrides, as for runner.py")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, _ = _bench.bench_config(args.overrides, profile=args.profile)
    w = cfg.worldmodel
    vcfg = VideoModelConfig.from_cfg(cfg, grounding_channels=CHANNELS if w.grounding else 0, track=bool(w.track),
                                     hand=bool(w.track_hand), hand_delta=bool(w.track_hand_delta),
                                     motion=bool(w.track_motion))
    torch.manual_seed(0)
    model = VideoModel(vcfg)
    data = episodes(vcfg, 10)
    extra = episodes(vcfg, 20) if w.track and w.track_play else None
    steppers = {"float32": Stepper(model, None, w.finetune_lr, w.motion_weight or 0.0),
                "bf16": Stepper(model, "bf16", w.finetune_lr, w.motion_weight or 0.0)}
    for s in steppers.values():
        s.run(data, extra, w.batch, 2)  # warm-up: allocator, kernels
    times: dict[str, list[float]] = {k: [] for k in steppers}
    for _ in range(args.rounds):
        for name, s in steppers.items():
            times[name].append(s.run(data, extra, w.batch, args.steps))
    fixed = [make_batch(data, model, w.batch, np.random.default_rng(100 + i), track_extra=extra) for i in range(4)]
    with torch.no_grad():
        losses = {}
        for name, s in steppers.items():
            s.model.eval()
            losses[name] = round(float(torch.stack([s.loss(b) for b in fixed]).mean()), 5)
    med = {k: statistics.median(v) for k, v in times.items()}
    report = {"profile": args.profile, "overrides": args.overrides, "threads": args.threads, "batch": w.batch,
              "rounds": args.rounds, "steps_per_round": args.steps,
              "trained_steps_each": 2 + args.rounds * args.steps,
              "model": {"grounding": bool(w.grounding), "track": bool(w.track), "track_play": bool(w.track_play),
                        "hand": vcfg.hand, "hand_delta": vcfg.hand_delta, "motion": vcfg.motion,
                        "hidden": vcfg.hidden, "blocks": vcfg.blocks, "keyframes": vcfg.keyframes},
              "median_step_seconds": {k: round(v, 4) for k, v in med.items()},
              "bf16_over_float32": round(statistics.median(b / f for b, f in zip(times["bf16"], times["float32"],
                                                                                  strict=True)), 3),
              "loss_on_fixed_batches": losses}
    if args.out is not None:
        write_json_atomic(args.out, report)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
