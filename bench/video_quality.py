"""The world model's held-out quality figures of a finished `finetune_video` stage, recomputed from its saved
model on the stage's own held-out episodes (`evaluate_heldout`, as the stage runs it), with the figures the
world-model quality gates read:

- gripper presence: of the agentview keyframes whose real frame shows the gripper, the share where the
  generated one does too (found), and shows it within one latent cell of the real one (located);
- moving-pixel PSNR and whole-frame SSIM at the last horizon (2.4 s at the quick profile), fine-tuned against
  copy-first-frame (both views; `per_view` gives each alone);
- the swap test's own-instruction score and margin, as the stage recorded them;
- the same figures for V's reconstruction of the real keyframes (decode(encode(real))): what a video model
  whose latents were perfect would score, i.e. how much of the gap is V's and how much the video model's;
- and for the oracle (`worldmodel/oracle.py`): the simulator from the same initial state, the scripted expert
  with a fresh style (speed, hover, noise). It is a perfect world model that samples another plausible future,
  as any generative model does, so its scores are the most a sampled future can agree with the recorded one.

With `--on train` every figure is measured instead on the regime's own demos, the episodes the model was
fine-tuned on (their recorded first frames, prompts and futures): a model that fails there under-fits rather
than fails to generalise. `--heldout-per-task N` measures on N fresh expert episodes per task instead of the
stage's `worldmodel.heldout_per_task`, for figures less at the mercy of a few episodes: the stage's own
episodes come first, with the rollout seeds the stage gave them, then the next seeds of each task. With
`--seed-start S` the episodes are instead the N per task from expert seed S on, none of them the stage's: a
block that choosing sampling settings on the first one never saw.

Every result lists its episodes (`episode_ids`: task, seed) and each model's per-episode gripper-located share,
so `bench/video_paired.py` can compare two models on the same episodes; `located_vs_base` / `located_vs_copy`
are the fine-tuned model's paired differences from the base and from copy-first-frame on them (the mean over
tasks of the per-episode difference, with a 95 % bootstrap interval stratified by task, `eval.paired`).

Reads the stage (it must be done); writes nothing into the outputs tree.

    python bench/video_quality.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --out docs/results/video_quality_quick_regime10.json
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import _bench
import numpy as np
import torch

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.annotate.caption import training_prompt
from dreamfoca.artifacts import Annotations, Demos, FinetunedVideo, Pretrain, PretrainVideo
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import episode_slices, load_video_frames
from dreamfoca.data.grounder import gripper_centroids
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.data.lerobot_io import IMAGE_KEY, open_dataset
from dreamfoca.data.recording import Episode
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.vision.encoder import to_tensor, to_uint8
from dreamfoca.worldmodel.evaluation import evaluate_heldout, gripper_agreement
from dreamfoca.worldmodel.metrics import horizon_metrics
from dreamfoca.worldmodel.model import Sampling
from dreamfoca.worldmodel.oracle import oracle_video


def _keyframes(ep, keyframes: int, stride: int) -> torch.Tensor | None:
    """The recorded keyframes (1 + k, 2, 3, H, W) of a held-out episode, k <= `keyframes`; None if too short."""
    k = min(keyframes, (len(ep) - 1) // stride)
    if k < 1:
        return None
    idx = np.arange(k + 1) * stride
    return torch.stack([to_tensor(ep.images[c][idx]) for c in CAMERAS], dim=1)


def _scores(pairs, keyframes: int) -> dict:
    """Per-horizon metrics (both views) and agentview gripper agreement of (predicted, recorded) keyframe pairs."""
    per: dict[str, list[list[float]]] = {}
    grip: dict[str, list[np.ndarray]] = {"found": [], "located": []}
    for pred, real in pairs:
        for v, cam in enumerate(CAMERAS):
            for key, values in horizon_metrics(pred[None, :, v], real[None, :, v]).items():
                padded = values + [np.nan] * (keyframes - len(values))
                per.setdefault(key, []).append(padded)
                per.setdefault(f"{key}_{cam}", []).append(padded)
        agree = gripper_agreement(gripper_centroids(to_uint8(pred[1:, 0])), gripper_centroids(to_uint8(real[1:, 0])))
        for key, vals in agree.items():
            grip[key].append(vals)
    out = {key: np.nanmean(np.array(v, dtype=np.float64), axis=0).round(3).tolist() for key, v in per.items()}
    for key, vals in grip.items():
        out[f"gripper_{key}_share"] = round(float(np.nanmean(np.concatenate(vals))), 3)
    return out


def _per_view(scores: dict) -> dict:
    """Last-horizon moving-pixel PSNR and SSIM of each view alone (the gates average both)."""
    return {cam: {"psnr_moving_last": scores[f"psnr_moving_{cam}"][-1], "ssim_last": scores[f"ssim_{cam}"][-1]}
            for cam in CAMERAS}


def _headline(scores: dict) -> dict:
    """The gate figures of a `_scores` result: last-horizon SSIM and moving-pixel PSNR (both views, and each
    alone), gripper shares."""
    return {"ssim_last": scores["ssim"][-1], "psnr_moving_last": scores["psnr_moving"][-1],
            "per_view": _per_view(scores), "gripper_found_share": scores["gripper_found_share"],
            "gripper_located_share": scores["gripper_located_share"]}


@torch.no_grad()
def reconstruction_ceiling(vision, episodes, keyframes: int, stride: int) -> dict:
    """The scores of V's reconstructions of the recorded keyframes (frame 0 given)."""
    def pairs():
        for ep, _, _ in episodes:
            real = _keyframes(ep, keyframes, stride)
            if real is not None:
                rec = torch.stack([vision.decode(vision.encode(real[:, v])) for v in range(2)], dim=1)
                rec[0] = real[0]
                yield rec, real
    return _scores(pairs(), keyframes)


def oracle_ceiling(episodes, keyframes: int, stride: int, image_size: int, max_steps: int) -> dict:
    """The scores of oracle videos (the episode's initial state, the expert with a fresh style) against the
    recorded keyframes; a video that ends first holds its last frame."""
    def pairs():
        for ep, _, _ in episodes:
            real = _keyframes(ep, keyframes, stride)
            if real is not None:
                k = len(real) - 1
                frames, _, _ = oracle_video(ep.task_name, ep.seed, ep.instruction, ep.seed + _bench.ORACLE_STYLE_OFFSET,
                                            image_size, max_steps, stride, k)
                held = np.minimum(np.arange(k + 1), len(frames[CAMERAS[0]]) - 1)
                yield torch.stack([to_tensor(frames[c][held]) for c in CAMERAS], dim=1), real
    return _scores(pairs(), keyframes)


def training_episodes(demos: Demos, rows: list[dict], regime: list[int]) -> list[tuple[Episode, str, dict]]:
    """The regime's demos as (episode, the prompt fine-tuning conditioned on, its sections), images only."""
    ds = open_dataset(demos.dataset, required=[IMAGE_KEY.format(c) for c in CAMERAS], check_videos=False)
    slices = episode_slices(ds)
    frames = {c: load_video_frames(ds, IMAGE_KEY.format(c)) for c in CAMERAS}
    seeds = {r["episode_index"]: r["seed"] for r in demos.rows}
    return [(Episode(rows[i]["task_name"], rows[i]["task"], seeds[i], True,
                     images={c: frames[c][slices[i]] for c in CAMERAS}, state=None, action=None, roi={}),
             training_prompt(rows[i]), rows[i]["sections"]) for i in regime]


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sample-steps", type=int, help="roll the stage's model out with this many Euler steps per "
                    "chunk instead of worldmodel.sample_steps (a sampling setting the stage was not run with)")
    ap.add_argument("--guidance", type=float, help="likewise for worldmodel.guidance")
    ap.add_argument("--track-guidance", type=float, help="likewise for worldmodel.track_guidance")
    ap.add_argument("--sample-noise", type=float, help="likewise for worldmodel.sample_noise (0: Euler steps)")
    ap.add_argument("--composite", type=float, help="decode composited onto the real first frame with this change "
                    "threshold (worldmodel.composite, which synthesize reads; the stage's own figures never are)")
    ap.add_argument("--recorded-track", action="store_true", help="a model with a gripper track follows each "
                    "episode's recorded one instead of its regressor's (how faithfully it draws where it is told)")
    ap.add_argument("--on", choices=("heldout", "train"), default="heldout",
                    help="the stage's held-out episodes, or the regime's demos the model was fine-tuned on")
    ap.add_argument("--heldout-per-task", type=int, help="fresh expert episodes per task (default: the stage's "
                    "worldmodel.heldout_per_task; the stage's episodes are the first of them)")
    ap.add_argument("--seed-start", type=int, help="the episodes' first expert seed per task instead of the "
                    "stage's worldmodel.heldout_seed_start (a fresh block; needs --heldout-per-task)")
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    base_args = ["stage=finetune_video", *(f"{k}={v}" for k, v in pairs.items())]
    dirs = {s: stage_dir(base_args, s, args.outputs) for s in ("pretrain", "pretrain_video", "demos", "annotate",
                                                                "finetune_video")}
    if not (dirs["finetune_video"] / "done.json").exists():
        raise SystemExit(f"not built yet: {dirs['finetune_video']}; run stage=finetune_video first")
    w = c.worldmodel
    pre = Pretrain(dirs["pretrain"])
    model, model_hash = FinetunedVideo(dirs["finetune_video"]).load(pre.vision_hash, w.stride)
    rows = Annotations(dirs["annotate"]).rows
    regime = Demos(dirs["demos"]).regime(c.regime)
    tasks = sorted({rows[i]["task_name"] for i in regime}, key=list(TARGET_TASKS).index)  # as the stage picks them
    per_task = args.heldout_per_task or w.heldout_per_task
    if per_task < 1 or (args.on == "train" and args.heldout_per_task):
        raise SystemExit("error: --heldout-per-task takes a count >= 1, and only with --on heldout")
    if args.seed_start is not None and (not args.heldout_per_task or args.seed_start < w.heldout_seed_start +
                                        w.heldout_per_task and args.seed_start + per_task > w.heldout_seed_start):
        raise SystemExit("error: --seed-start needs --heldout-per-task and a block of seeds apart from the stage's "
                         f"({w.heldout_seed_start} to {w.heldout_seed_start + w.heldout_per_task - 1})")
    if args.on == "train":
        held = training_episodes(Demos(dirs["demos"]), rows, regime)
    elif args.seed_start is not None:
        held = heldout_episodes(tasks, per_task, args.seed_start, c.sim.image_size, c.sim.max_steps)
    else:  # the stage's episodes first, in its order, so each keeps its rollout seed (evaluate_heldout: seed + i)
        own = min(per_task, w.heldout_per_task)
        held = heldout_episodes(tasks, own, w.heldout_seed_start, c.sim.image_size, c.sim.max_steps) + \
            heldout_episodes(tasks, per_task - own, w.heldout_seed_start + own, c.sim.image_size, c.sim.max_steps)
    stage_sampling = Sampling.from_cfg(c)
    given = {"steps": args.sample_steps, "guidance": args.guidance, "track_guidance": args.track_guidance,
             "noise": args.sample_noise}
    sampling = replace(stage_sampling, **{k: v for k, v in given.items() if v is not None})
    composite = args.composite if args.composite is not None else w.composite
    own_sampling = sampling == stage_sampling and (composite, args.on, per_task, args.recorded_track,
                                                   args.seed_start) == (None, "heldout", w.heldout_per_task, False,
                                                                        None)
    start = time.time()
    base = PretrainVideo(dirs["pretrain_video"]).load(pre.vision_hash)
    summary, _ = evaluate_heldout({"finetuned": model, "base": base}, pre.vision, held,
                                  w.eval_keyframes, w.stride, sampling, c.seed, composite,
                                  recorded_track=args.recorded_track)
    ceiling = reconstruction_ceiling(pre.vision, held, w.eval_keyframes, w.stride)
    oracle = oracle_ceiling(held, w.eval_keyframes, w.stride, c.sim.image_size, c.sim.max_steps)
    recorded = json.loads((dirs["finetune_video"] / "metrics.json").read_text())
    ft, copy = summary["finetuned"], summary["copy_first_frame"]
    ids = [(ep.task_name, int(ep.seed)) for ep, _, _ in held]
    located = {n: s["gripper_located_per_episode"] for n, s in summary.items()}
    trials = {n: _bench.episode_trials(ids, v) for n, v in located.items()}
    swap = recorded["swap_test"]["finetuned"] if own_sampling else {}  # the stage's, at its own sampling only
    result = {
        "finetune_video_dir": str(dirs["finetune_video"].relative_to(args.outputs)), "model_hash": model_hash,
        "episodes": args.on, "heldout_episodes": len(held),
        "horizon_s": round(w.eval_keyframes * w.stride / CONTROL_HZ, 2),
        "sampling": {**asdict(sampling), "composite": composite,
                     "recorded_track": args.recorded_track, "the_stage's_own": own_sampling},
        "gripper_found_share": {n: s["gripper_found_share"] for n, s in summary.items()},
        "gripper_located_share": {n: s["gripper_located_share"] for n, s in summary.items()},
        "located_vs_base": _bench.paired_episodes(trials["finetuned"], trials["base"]),
        "located_vs_copy": _bench.paired_episodes(trials["finetuned"], trials["copy_first_frame"]),
        "psnr_moving_last": {n: s["psnr_moving"][-1] for n, s in summary.items()},
        "psnr_moving_finetuned_minus_copy": round(ft["psnr_moving"][-1] - copy["psnr_moving"][-1], 3),
        "ssim_last": {n: s["ssim"][-1] for n, s in summary.items()},
        "ssim_finetuned_minus_copy": round(ft["ssim"][-1] - copy["ssim"][-1], 3),
        "per_view": {n: _per_view(s) for n, s in summary.items()},
        "swap_own_instruction_score": swap.get("own_instruction_score"), "swap_margin": swap.get("instruction_margin"),
        "recomputed_equals_recorded": {k: summary["finetuned"][k] == recorded["heldout"]["finetuned"][k]
                                       for k in ("psnr", "ssim", "psnr_moving")} if own_sampling else None,
        "vision_reconstruction": _headline(ceiling), "oracle": _headline(oracle),
        "episode_ids": ids, "gripper_located_per_episode": located,
        "heldout": {**summary, "vision_reconstruction": ceiling, "oracle": oracle},
        "seconds": round(time.time() - start, 1),
    }
    write_json_atomic(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "heldout"}, indent=1))


if __name__ == "__main__":
    main()
