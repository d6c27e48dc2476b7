"""The gripper-track regressor alone, by what it learns from: the regime's demos, the demos and as many play episodes of
their scenes in every minibatch (`worldmodel.track_play`), or those play episodes alone.

Each arm starts from the same base video model (`pretrain_video`, widened with grounding and a track as
`finetune_video` widens it) and trains only the track regressor and the text encoder it reads, on the track loss
alone, with the fine-tuning's optimiser, steps and batch (`train_video_model(..., track_only=True)`). It is then
scored on fresh held-out expert episodes (`--heldout-per-task` per task, the stage's seeds first): of the
keyframes whose real frame shows the gripper, the share where its centroid is within one latent cell of the real
one, for the first chunk and chained to the held-out horizon as a rollout chains it (`track_located`). A video
model that draws the gripper where its track says cannot place it more often than its track does, so this is
what the track's data buys the gripper-located figure at most.

Reads the stages it needs (they must be done: `pretrain_video` and `annotate`); writes nothing into the outputs
tree.

    python bench/track_probe.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --out docs/results/track_probe_quick_regime10.json worldmodel.base_motion_weight=3
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import _bench

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.artifacts import Annotations, Demos, Pretrain, PretrainVideo, Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.worldmodel.data import demo_episodes, scene_episodes, suite_episodes
from dreamfoca.worldmodel.evaluation import heldout_latents, track_located
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import with_grounding, with_track
from dreamfoca.worldmodel.train import train_video_model

ARMS = ("demos", "demos_and_play", "play")


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--heldout-per-task", type=int, default=6, help="fresh expert episodes per task")
    ap.add_argument("--steps", type=int, help="training steps per arm (default worldmodel.finetune_steps)")
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    base_args = ["stage=finetune_video", *(f"{k}={v}" for k, v in pairs.items())]
    dirs = {s: stage_dir(base_args, s, args.outputs) for s in ("pretrain", "pretrain_video", "demos", "annotate")}
    for s in ("pretrain_video", "annotate"):
        if not (dirs[s] / "done.json").exists():
            raise SystemExit(f"not built yet: {dirs[s]}; run stage={s} first")
    if args.heldout_per_task < 1:
        raise SystemExit("error: --heldout-per-task takes a count >= 1")
    w = c.worldmodel
    cache = args.outputs / "_cache" / "features"
    pre = Pretrain(dirs["pretrain"])
    demos = Demos(dirs["demos"])
    regime = demos.regime(c.regime)
    rows = Annotations(dirs["annotate"]).rows
    demo_eps = demo_episodes(demos.dataset, rows, regime, pre.vision, pre.vision_hash, cache, True, True)
    play = Suite(PretrainVideo(dirs["pretrain_video"]).upstream("play"))
    scenes = {TARGET_TASKS[rows[i]["task_name"]].scene for i in regime}
    play_eps = suite_episodes(play.dataset, play.rows, pre.vision, pre.vision_hash, cache, True,
                              scene_episodes(play.rows, scenes), tracked=True)
    if not play_eps:
        raise SystemExit(f"error: {play.root} has no play episode in the regime's scenes; set play.tasks=multitask")
    tasks = sorted({rows[i]["task_name"] for i in regime}, key=list(TARGET_TASKS).index)
    held = heldout_latents(heldout_episodes(tasks, args.heldout_per_task, w.heldout_seed_start, c.sim.image_size,
                                            c.sim.max_steps), pre.vision)
    steps = args.steps or w.finetune_steps
    base = PretrainVideo(dirs["pretrain_video"]).load(pre.vision_hash)
    data = {"demos": (demo_eps, None), "demos_and_play": (demo_eps, play_eps), "play": (play_eps, None)}
    arms = {}
    for arm in args.arms:
        episodes, extra = data[arm]
        model = with_track(base if base.cfg.grounding_channels else with_grounding(base, CHANNELS))
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith(("track.", "text.")))
        start = time.time()
        losses = train_video_model(model, episodes, steps=steps, batch=w.batch, lr=w.finetune_lr, seed=c.seed,
                                   desc=f"track ({arm})", track_extra=extra, track_only=True)
        model.eval()
        arms[arm] = {"first_chunk_located": track_located(model, held),
                     "located_to_horizon": track_located(model, held, w.eval_keyframes),
                     "final_loss": round(sum(losses[-50:]) / len(losses[-50:]), 6),
                     "train_seconds": round(time.time() - start, 1)}
        print(arm, arms[arm], flush=True)
    result = {"pretrain_video_dir": str(dirs["pretrain_video"].relative_to(args.outputs)),
              "vision_hash": pre.vision_hash, "demos": len(demo_eps), "play_episodes": len(play_eps),
              "play_scenes": sorted(scenes), "heldout_episodes": len(held), "horizon_keyframes": w.eval_keyframes,
              "steps": steps, "batch": w.batch, "lr": w.finetune_lr, "arms": arms}
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
