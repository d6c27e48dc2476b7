"""The gripper-track regressor alone, by what it learns from: the regime's demos, the demos and as many play episodes of
their scenes in every minibatch (`worldmodel.track_play`), or those play episodes alone.

Each arm starts from the same base video model (`pretrain_video`, widened with grounding and a track as
`finetune_video` widens it) and trains only the track regressor and the text encoder it reads, on the track loss
alone, with the fine-tuning's optimiser, steps and batch (`train_video_model(..., track_only=True)`). It is then
scored on fresh held-out expert episodes (`--heldout-per-task` per task, the stage's seeds first): of the
keyframes whose real frame shows the gripper, the share where its centroid is within one latent cell of the real
one, for the first chunk and chained to the held-out horizon as a rollout chains it (`track_located`). A video
model that draws the gripper where its track says cannot place it more often than its track does, so this is
what the track's data buys the gripper-located figure at most. With `worldmodel.track_hand=true` the track
carries the hand's states too and each arm also reports the regressor's mean hand-height error (cm, first chunk
and to the horizon); with `worldmodel.track_motion=true` the regressor also reads each episode's described motion
(`annotate/motion.py`). `--expert-draws N` adds the hand-height error of the expert itself, rerun N times from
each held-out episode's initial state with fresh styles and averaged: the best a regressor that knows the scene
and the instruction but not the style can do (and a regressor reading the described motion can do better).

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
import numpy as np

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.artifacts import Annotations, Demos, Pretrain, PretrainVideo, Suite
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.experts import ScriptedExpert
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.worldmodel.data import demo_episodes, scene_episodes, suite_episodes
from dreamfoca.worldmodel.evaluation import heldout_latents, track_hand_height_error, track_located
from dreamfoca.worldmodel.grounding import CHANNELS
from dreamfoca.worldmodel.model import with_grounding, with_track
from dreamfoca.worldmodel.train import train_video_model

ARMS = ("demos", "demos_and_play", "play")


def expert_mean_height_error(episodes, keyframes: int, stride: int, draws: int, image_size: int,
                             max_steps: int) -> float:
    """Mean absolute error (cm) of the hand height over the first `keyframes` keyframes, per held-out episode as
    `track_hand_height_error` counts them, of the mean of `draws` reruns of the expert with fresh styles."""
    errors = []
    for ep, _, _ in episodes:
        k = min(keyframes, (len(ep) - 1) // stride)
        if k < 1:
            continue
        env = TabletopEnv(ep.task_name, image_size=image_size, max_steps=max_steps)
        heights = []
        for d in range(draws):
            obs, _ = env.reset(seed=ep.seed)
            expert = ScriptedExpert(env, ep.seed + _bench.ORACLE_STYLE_OFFSET + 1000 * d)
            z = [obs["agent_pos"][2]]
            while len(z) <= k * stride:
                action = expert.act()
                if expert.done:
                    break
                obs, *_ = env.step(action)
                z.append(obs["agent_pos"][2])
            heights.append(np.array(z)[np.minimum(stride * np.arange(1, k + 1), len(z) - 1)])
        env.close()
        errors.append(np.abs(np.mean(heights, axis=0) - ep.state[stride * np.arange(1, k + 1), 2]))
    return round(100 * float(np.concatenate(errors).mean()), 2)


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--heldout-per-task", type=int, default=6, help="fresh expert episodes per task")
    ap.add_argument("--steps", type=int, help="training steps per arm (default worldmodel.finetune_steps)")
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    ap.add_argument("--expert-draws", type=int, default=0, help="also the expert's own mean of this many reruns "
                    "with fresh styles (hand height; 0: off)")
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
    hand, motion = bool(w.track_hand), bool(w.track_motion)
    demo_eps = demo_episodes(demos.dataset, rows, regime, pre.vision, pre.vision_hash, cache, True, True, hand, motion)
    play = Suite(PretrainVideo(dirs["pretrain_video"]).upstream("play"))
    scenes = {TARGET_TASKS[rows[i]["task_name"]].scene for i in regime}
    play_eps = suite_episodes(play.dataset, play.rows, pre.vision, pre.vision_hash, cache, True,
                              scene_episodes(play.rows, scenes), tracked=True, hand=hand, motion=motion)
    if not play_eps:
        raise SystemExit(f"error: {play.root} has no play episode in the regime's scenes; set play.tasks=multitask")
    tasks = sorted({rows[i]["task_name"] for i in regime}, key=list(TARGET_TASKS).index)
    held_raw = heldout_episodes(tasks, args.heldout_per_task, w.heldout_seed_start, c.sim.image_size, c.sim.max_steps)
    held = heldout_latents(held_raw, pre.vision, hand, motion)
    expert = {}
    if args.expert_draws:
        expert = {"expert_mean_hand_height_error_cm": {
            "draws": args.expert_draws,
            "first_chunk": expert_mean_height_error(held_raw, c.worldmodel.keyframes, w.stride, args.expert_draws,
                                                    c.sim.image_size, c.sim.max_steps),
            "to_horizon": expert_mean_height_error(held_raw, w.eval_keyframes, w.stride, args.expert_draws,
                                                   c.sim.image_size, c.sim.max_steps)}}
        print(expert, flush=True)
    steps = args.steps or w.finetune_steps
    base = PretrainVideo(dirs["pretrain_video"]).load(pre.vision_hash)
    data = {"demos": (demo_eps, None), "demos_and_play": (demo_eps, play_eps), "play": (play_eps, None)}
    arms = {}
    for arm in args.arms:
        episodes, extra = data[arm]
        model = with_track(base if base.cfg.grounding_channels else with_grounding(base, CHANNELS), hand, motion)
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith(("track.", "text.")))
        start = time.time()
        losses = train_video_model(model, episodes, steps=steps, batch=w.batch, lr=w.finetune_lr, seed=c.seed,
                                   desc=f"track ({arm})", track_extra=extra, track_only=True)
        model.eval()
        arms[arm] = {"first_chunk_located": track_located(model, held),
                     "located_to_horizon": track_located(model, held, w.eval_keyframes),
                     **({"first_chunk_hand_height_error_cm": track_hand_height_error(model, held),
                         "hand_height_error_to_horizon_cm": track_hand_height_error(model, held, w.eval_keyframes)}
                        if hand else {}),
                     "final_loss": round(sum(losses[-50:]) / len(losses[-50:]), 6),
                     "train_seconds": round(time.time() - start, 1)}
        print(arm, arms[arm], flush=True)
    result = {"pretrain_video_dir": str(dirs["pretrain_video"].relative_to(args.outputs)),
              "vision_hash": pre.vision_hash, "track_hand": hand, "track_motion": motion,
              "demos": len(demo_eps), "play_episodes": len(play_eps),
              "play_scenes": sorted(scenes), "heldout_episodes": len(held), "horizon_keyframes": w.eval_keyframes,
              "steps": steps, "batch": w.batch, "lr": w.finetune_lr, "arms": arms, **expert}
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
