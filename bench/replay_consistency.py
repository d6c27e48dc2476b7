"""Replay consistency of a finished outputs tree: the regime's IDM labels each video, and its labels are replayed
open loop in the simulator from the video's initial state (`dreamfoca.eval.replay`). Three sources, one IDM:

- the world model's kept synthetic videos (`synthesize.source=worldmodel`),
- the simulator's videos of the same plan (`synthesize.source=oracle`), kept by the same critic,
- fresh held-out expert episodes (the IDM's own held-out set), at the same keyframe stride, cut to the synthetic
  videos' length (`synth.max_keyframes`) and whole,

and, as the check of the replay itself, the held-out episodes' own recorded actions (a perfect labeller). Each
source also reports where its replays grasp (`grasp_height_cm`: the hand's height at the first close command), so
a source that fails for a hand that closes above the cube shows it. With several `--labels`, the same videos are
labelled and replayed under each, and each later one is paired with the first, video by video. `--idm KEY=VALUE`
adds a second IDM (the idm stage planned with those overrides too, e.g. `idm.blur=3`; it must be built): it
labels the same videos under each labelling as well, each paired with the first IDM's same labelling.

Labels `plan` (e.g. `--labels state plan`) replay each video with the hand path it was made from in place of the
path the IDM reads from its frames (`idm.label.planned_labels`; the gripper stays the IDM's): a world model's
videos with the plan its hand track drew them from (`synthesize`'s `hand_path`), the oracle's with its expert's
recorded path, the held-out episodes with theirs. Paired with `state`, video by video, it says whether the plan was
executable, apart from how faithfully the video draws it and the IDM reads it.

Reads the stages it needs (they must be done); writes nothing into the outputs tree.

    python bench/replay_consistency.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --out docs/results/replay_consistency_quick_regime10.json [--labels state grasp plan] [--idm idm.blur=3]
"""

from __future__ import annotations

import time
from pathlib import Path

import _bench
import numpy as np
import torch
from scipy.stats import binom

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.artifacts import Demos, IDMArtifact, Pretrain, Synthetic
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.eval.replay import Replay, ReplayJob, replay, replay_consistency, replay_summary
from dreamfoca.idm import IGM_LABELS
from dreamfoca.idm.label import dataset_videos, episode_replay_jobs, synthetic_labeller
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.pipeline.config import training_seed
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import TARGET_TASKS


def synthetic_jobs(syn: Synthetic, demos: Demos, idm, pre: Pretrain, cache: Path, stride: int, labels: str,
                   seed: int) -> list[ReplayJob]:
    """The kept videos of a synthesize stage, labelled as `igm` labels them."""
    if not syn.rows:
        return []
    rows = syn.replay_rows(demos.seeds)
    label = synthetic_labeller(idm, stride, labels, seed, syn)
    jobs = []
    for k, lat, _, _ in dataset_videos(syn.dataset, pre.vision, pre.vision_hash, cache, None, 1):
        r = rows[k]
        actions, _ = label(k, lat)
        jobs.append(ReplayJob(r["source_task"], r["demo_seed"], r["instruction"], actions))
    return jobs


def paired_outcomes(first: list[Replay], other: list[Replay]) -> dict:
    """Two labellings of the same videos: how many replay under both, under one only, and McNemar's exact
    two-sided p of the discordant videos (the chance of so lopsided a split were either labelling as good)."""
    a = np.array([r.achieved for r in first])
    b = np.array([r.achieved for r in other])
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    n = only_a + only_b
    p = min(1.0, 2 * float(binom.cdf(min(only_a, only_b), n, 0.5))) if n else 1.0
    return {"videos": len(a), "both": int((a & b).sum()), "first_only": only_a, "other_only": only_b,
            "difference": int(b.sum() - a.sum()), "mcnemar_p": round(p, 4)}


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--labels", nargs="+", choices=IGM_LABELS,
                    help="ways of labelling (igm.labels) to replay the same videos under; the first fills "
                         "`sources`, each other one `compared` with its paired counts against the first "
                         "(default: the config's igm.labels)")
    ap.add_argument("--idm", nargs="+", default=[], metavar="KEY=VALUE",
                    help="overrides of a second IDM (idm.* keys) whose labels of the same videos are paired with "
                         "the first IDM's, labelling by labelling")
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    base = [f"{k}={v}" for k, v in pairs.items()]
    igm = ["stage=igm", *base]
    dirs = {s: stage_dir(igm, s, args.outputs) for s in ("pretrain", "demos", "idm", "synthesize")}
    dirs["oracle"] = stage_dir([*igm, "synthesize.source=oracle"], "synthesize", args.outputs)
    if args.idm:
        if any(not a.startswith("idm.") for a in args.idm):
            raise SystemExit(f"error: --idm takes idm.* overrides only (got {' '.join(args.idm)}): the videos "
                             f"and the other stages stay the first IDM's")
        _bench.bench_config([*args.overrides, *args.idm], profile=args.profile, regime=args.regime)  # checks them
        dirs["idm_other"] = stage_dir([*igm, *args.idm], "idm", args.outputs)
    missing = [str(d) for d in dirs.values() if not (d / "done.json").exists()]
    if missing:
        raise SystemExit(f"not built yet: {', '.join(missing)}; run the ablation (or those stages) first")
    pre = Pretrain(dirs["pretrain"])
    demos = Demos(dirs["demos"])
    regime = set(demos.regime(args.regime))
    idms = {"": IDMArtifact(dirs["idm"]).load(pre.vision_hash)[0]}
    if args.idm:
        idms[" ".join(args.idm)] = IDMArtifact(dirs["idm_other"]).load(pre.vision_hash)[0]
    stride, seed = c.worldmodel.stride, training_seed(c)
    modes = args.labels or [c.igm.labels]
    cache = args.outputs / "_cache" / "features"
    start = time.time()
    result: dict = {"profile": args.profile, "regime": args.regime, "overrides": args.overrides,
                    "idm_dir": str(dirs["idm"].relative_to(args.outputs)), "stride": stride, "labels": modes[0],
                    "max_keyframes": c.synth.max_keyframes, "sources": {}}
    held = heldout_episodes(list(TARGET_TASKS), c.idm.heldout_per_task, c.worldmodel.heldout_seed_start,
                            c.sim.image_size, c.sim.max_steps)
    episodes = [ep for ep, _, _ in held]
    latents = [torch.stack([pre.vision.encode_uint8(ep.images[cam]) for cam in CAMERAS], 1) for ep in episodes]

    synthetic = {name: (key, Synthetic(dirs[key]))
                 for name, key in (("worldmodel", "synthesize"), ("oracle", "oracle"))}

    def jobs(idm, labels: str) -> dict[str, list[ReplayJob]]:
        out = {name: synthetic_jobs(syn, demos, idm, pre, cache, stride, labels, seed)
               for name, (_, syn) in synthetic.items()}
        for name, cap in (("heldout_real_cut", c.synth.max_keyframes), ("heldout_real_whole", None)):
            out[name] = episode_replay_jobs(idm, episodes, latents, stride, labels, seed, keyframes=cap)
        return out

    if args.idm:
        result["other_idm"] = {"overrides": args.idm, "idm_dir": str(dirs["idm_other"].relative_to(args.outputs))}
    replays: dict[str, dict[str, list[Replay]]] = {}
    for variant, idm in idms.items():
        for labels in modes:
            key = f"{variant} {labels}".strip()  # the first IDM's labellings are named by their labels alone
            per = jobs(idm, labels)
            replays[key] = {name: [replay(j) for j in js] for name, js in per.items()}
            summaries = {name: replay_summary((j.instruction, r) for j, r in zip(per[name], rs, strict=True))
                         for name, rs in replays[key].items()}
            for name, (stage, syn) in synthetic.items():
                summaries[name] = {"synthesize_dir": str(dirs[stage].relative_to(args.outputs)),
                                   "kept": syn.stats["kept"], "rollouts": syn.stats["rollouts"], **summaries[name]}
                extra = [r["source_episode"] not in regime for r in syn.rows]
                if any(extra):  # a plan with synth.extra_starts: the regime's first frames and the others apart
                    summaries[name]["by_start"] = {
                        part: replay_summary((j.instruction, r) for j, r, e in
                                             zip(per[name], replays[key][name], extra, strict=True) if e == want)
                        for part, want in (("regime", False), ("extra_starts", True))}
            if key == modes[0]:
                result["sources"] = summaries
                result["sources"]["heldout_expert_actions"] = replay_consistency(
                    ReplayJob(ep.task_name, ep.seed, ep.instruction, ep.action) for ep, _, _ in held)
                continue
            entry = {"sources": summaries,
                     "paired_against_first": {name: paired_outcomes(replays[modes[0]][name], rs)
                                              for name, rs in replays[key].items()}}
            if variant:  # the same labelling by the first IDM
                entry["paired_against_first_idm"] = {name: paired_outcomes(replays[labels][name], rs)
                                                     for name, rs in replays[key].items()}
            result.setdefault("compared", {})[key] = entry
    result["seconds"] = round(time.time() - start, 1)
    write_json_atomic(args.out, result)
    for key in replays:
        rows = result["sources"] if key == modes[0] else result["compared"][key]["sources"]
        for name, r in rows.items():
            print(f"{key:6s} {name:22s} {r['achieved']:4d} / {r['videos']:4d} = {r['share']}, grasp at "
                  f"{r['grasp_height_cm']['mean']} ± {r['grasp_height_cm']['std']} cm")
        if key == modes[0]:
            continue
        fields = [(modes[0], "paired_against_first"), (key.split()[-1], "paired_against_first_idm")]
        for against, field in fields[:1] if fields[1][0] == modes[0] else fields:  # the same pairing once
            for name, d in result["compared"][key].get(field, {}).items():
                print(f"{key:6s} {name:22s} vs {against}: {d['difference']:+d} ({d['first_only']} lost, "
                      f"{d['other_only']} gained), McNemar p = {d['mcnemar_p']}")


if __name__ == "__main__":
    main()
