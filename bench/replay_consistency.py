"""Replay consistency of a finished outputs tree: the regime's IDM labels each video, and its labels are replayed
open loop in the simulator from the video's initial state (`dreamfoca.eval.replay`). Three sources, one IDM:

- the world model's kept synthetic videos (`synthesize.source=worldmodel`),
- the simulator's videos of the same plan (`synthesize.source=oracle`), kept by the same critic,
- fresh held-out expert episodes (the IDM's own held-out set), at the same keyframe stride, cut to the synthetic
  videos' length (`synth.max_keyframes`) and whole,

and, as the check of the replay itself, the held-out episodes' own recorded actions (a perfect labeller). Each
source also reports where its replays grasp (`grasp_height_cm`: the hand's height at the first close command), so
a source that fails for a hand that closes above the cube shows it.

Reads the stages it needs (they must be done); writes nothing into the outputs tree.

    python bench/replay_consistency.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --out docs/results/replay_consistency_quick_regime10.json
"""

from __future__ import annotations

import time
from pathlib import Path

import _bench
import torch

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.artifacts import Demos, IDMArtifact, Pretrain, Synthetic
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.eval.replay import ReplayJob, replay_consistency
from dreamfoca.idm.label import dataset_videos, episode_replay_jobs, label_video, video_seed
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.pipeline.config import training_seed
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import TARGET_TASKS


def synthetic_jobs(syn: Synthetic, demos: Demos, idm, pre: Pretrain, cache: Path, stride: int, labels: str,
                   seed: int) -> list[ReplayJob]:
    """The kept videos of a synthesize stage, labelled as `igm` labels them."""
    if not syn.rows:
        return []
    seeds = demos.seeds
    jobs = []
    for k, lat, _, _ in dataset_videos(syn.dataset, pre.vision, pre.vision_hash, cache, None, 1):
        r = syn.rows[k]
        actions, _ = label_video(idm, lat, stride, labels, seed=video_seed(seed, k))
        jobs.append(ReplayJob(r["source_task"], seeds[r["source_episode"]], r["instruction"], actions))
    return jobs


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    base = [f"{k}={v}" for k, v in pairs.items()]
    igm = ["stage=igm", *base]
    dirs = {s: stage_dir(igm, s, args.outputs) for s in ("pretrain", "demos", "idm", "synthesize")}
    dirs["oracle"] = stage_dir([*igm, "synthesize.source=oracle"], "synthesize", args.outputs)
    missing = [str(d) for d in dirs.values() if not (d / "done.json").exists()]
    if missing:
        raise SystemExit(f"not built yet: {', '.join(missing)}; run the ablation (or those stages) first")
    pre = Pretrain(dirs["pretrain"])
    demos = Demos(dirs["demos"])
    idm, _ = IDMArtifact(dirs["idm"]).load(pre.vision_hash)
    stride, labels, seed = c.worldmodel.stride, c.igm.labels, training_seed(c)
    cache = args.outputs / "_cache" / "features"
    start = time.time()
    result: dict = {"profile": args.profile, "regime": args.regime, "overrides": args.overrides,
                    "idm_dir": str(dirs["idm"].relative_to(args.outputs)), "stride": stride, "labels": labels,
                    "max_keyframes": c.synth.max_keyframes, "sources": {}}
    for name, key in (("worldmodel", "synthesize"), ("oracle", "oracle")):
        syn = Synthetic(dirs[key])
        summary = replay_consistency(synthetic_jobs(syn, demos, idm, pre, cache, stride, labels, seed))
        result["sources"][name] = {"synthesize_dir": str(dirs[key].relative_to(args.outputs)),
                                   "kept": syn.stats["kept"], "rollouts": syn.stats["rollouts"], **summary}
    held = heldout_episodes(list(TARGET_TASKS), c.idm.heldout_per_task, c.worldmodel.heldout_seed_start,
                            c.sim.image_size, c.sim.max_steps)
    episodes = [ep for ep, _, _ in held]
    latents = [torch.stack([pre.vision.encode_uint8(ep.images[cam]) for cam in CAMERAS], 1) for ep in episodes]
    for name, cap in (("heldout_real_cut", c.synth.max_keyframes), ("heldout_real_whole", None)):
        result["sources"][name] = replay_consistency(
            episode_replay_jobs(idm, episodes, latents, stride, labels, seed, keyframes=cap))
    result["sources"]["heldout_expert_actions"] = replay_consistency(
        ReplayJob(ep.task_name, ep.seed, ep.instruction, ep.action) for ep, _, _ in held)
    result["seconds"] = round(time.time() - start, 1)
    write_json_atomic(args.out, result)
    for name, r in result["sources"].items():
        print(f"{name:22s} {r['achieved']:4d} / {r['videos']:4d} = {r['share']}, grasp at "
              f"{r['grasp_height_cm']['mean']} ± {r['grasp_height_cm']['std']} cm")


if __name__ == "__main__":
    main()
