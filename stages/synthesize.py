"""Stage `synthesize`: action-free rollout videos from the fine-tuned video model, filtered by the critic.

Sources are the regime's real demos: each real first frame with its own prompt and with every prompt
variation whose source task it belongs to, N rollouts each. `synthesize.source=oracle` makes the same plan's
videos with the simulator instead (`worldmodel.oracle`: the demo's initial state, the scripted expert, a fresh
style), the ceiling of a perfect world model; both sources are scored, boxed and written identically.
Every rollout is cached atomically as it is made (an interrupted run resumes without duplicates); the
LeRobot dataset of the kept videos is built at the end in `dataset.partial` and renamed. Synthetic episodes
carry `observation.roi.*` from the colour grounder.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np
import torch
from tqdm import tqdm

from dreamfoca.annotate.caption import synthesis_prompt
from dreamfoca.atomic import write_bytes_atomic, write_jsonl_atomic
from dreamfoca.data import grounder
from dreamfoca.data.lerobot_io import write_dataset
from dreamfoca.data.preview import frame_grid, write_preview_mp4
from dreamfoca.data.recording import Episode
from dreamfoca.pipeline.dag import Rule, StageContext, register, write_json_atomic
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS
from dreamfoca.vision.encoder import CheckpointError, load_vision, to_tensor, to_uint8
from dreamfoca.worldmodel.checkpoint import load_video_model
from dreamfoca.worldmodel.critic import Critic
from dreamfoca.worldmodel.data import encoded_dataset, first_frames, read_rows
from dreamfoca.worldmodel.grounding import instruction_maps
from dreamfoca.worldmodel.oracle import oracle_video
from dreamfoca.worldmodel.train import rollout


def plan_jobs(rows: dict[int, dict], regime: list[int], variations: list[dict], n: int, seed: int,
              use_variations: bool) -> list[dict]:
    """Deterministic list of rollouts: (source episode, instruction, prompt, sample index, seed)."""
    jobs = []
    for ep in regime:
        row = rows[ep]
        prompts = [(row["task"], synthesis_prompt(row))]
        if use_variations:
            prompts += [(v["instruction"], synthesis_prompt(row, v["instruction"]))
                        for v in variations if v["source"] == row["task_name"]]
        for p_idx, (instruction, prompt) in enumerate(prompts):
            for k in range(n):
                job_seed = seed * 1_000_003 + ep * 1009 + p_idx * 101 + k
                jobs.append({"id": f"ep{ep:05d}_p{p_idx}_s{k}", "source_episode": ep, "source_task": row["task_name"],
                             "instruction": instruction, "prompt": prompt, "sample": k, "seed": job_seed,
                             "is_variation": p_idx > 0})
    return jobs


def _save_npz(path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def _save_rollout(path, frames: dict[str, np.ndarray], latents: torch.Tensor, job: dict, critic: Critic,
                  **extra) -> None:
    """Score one rollout with the critic, box its named objects with the grounder, cache it atomically: the same
    fields whichever source made the frames. latents (1 + K, views, C, h, w)."""
    scene = SCENES[TARGET_TASKS[job["source_task"]].scene]
    score = critic.score(frames["agentview"], latents, job["instruction"], scene)
    goals = parse_instruction(job["instruction"], scene)
    named = sorted({g.obj for g in goals} | {g.target for g in goals if g.kind != "push"})
    roi = {cam: grounder.track_boxes(frames[cam], named, cam) for cam in CAMERAS}
    _save_npz(path, **{f"img_{cam}": frames[cam] for cam in CAMERAS}, **{f"roi_{cam}": roi[cam] for cam in CAMERAS},
              critic=np.array(json.dumps(score.as_dict())), **extra)


def run(ctx: StageContext) -> None:
    c = ctx.cfg
    s = c.synth
    pre, demos, ann = (ctx.inputs[k] for k in ("pretrain", "demos", "annotate"))
    vision = load_vision(pre / "vision.pt")
    vision_hash = json.loads((pre / "metrics.json").read_text())["vision_hash"]
    oracle = c.synthesize.source == "oracle"
    regime = json.loads((demos / "regimes.json").read_text())["regimes"][str(c.regime)]
    rows = {r["episode_index"]: r for r in read_rows(ann / "annotations.jsonl")}
    variations = json.loads((ann / "prompt_variations.json").read_text())
    latents = encoded_dataset(demos / "dataset", vision, vision_hash, ctx.out_dir.parents[1] / "_cache" / "features")
    stride = c.worldmodel.stride
    fps = CONTROL_HZ // stride
    critic = Critic(Critic.calibrate([latents[i] for i in regime], stride))
    jobs = plan_jobs(rows, regime, variations, s.rollouts_per_episode, c.seed, s.use_variations)
    cache = ctx.out_dir / "rollouts"
    cache.mkdir(exist_ok=True)
    todo = [j for j in jobs if not (cache / f"{j['id']}.npz").exists()]
    ctx.logger.info("%d %s rollouts planned, %d cached, %d to generate", len(jobs), c.synthesize.source,
                    len(jobs) - len(todo), len(todo))
    if oracle:
        model_hash = None
        demo_seeds = {r["episode_index"]: int(r["seed"]) for r in read_rows(demos / "episodes.jsonl")}
        for j in tqdm(todo, desc="synthesize (oracle)"):
            frames, success = oracle_video(j["source_task"], demo_seeds[j["source_episode"]], j["instruction"],
                                           j["seed"], c.sim.image_size, c.sim.max_steps, stride, s.max_keyframes)
            with torch.no_grad():
                lat = torch.stack([vision.encode(to_tensor(frames[cam])) for cam in CAMERAS], dim=1)
            _save_rollout(cache / f"{j['id']}.npz", frames, lat, j, critic, expert_success=np.array(success))
    else:
        model_hash = _worldmodel_rollouts(ctx, vision, vision_hash, latents, todo, critic, cache)
    _write_outputs(ctx, jobs, cache, model_hash, fps, critic.limit)


def _worldmodel_rollouts(ctx: StageContext, vision, vision_hash: str, latents, todo: list[dict], critic: Critic,
                         cache) -> str:
    """Roll the fine-tuned video model out for every job not cached yet; returns the model's hash."""
    s, w = ctx.cfg.synth, ctx.cfg.worldmodel
    ft, demos = ctx.inputs["finetune_video"], ctx.inputs["demos"]
    model, extra = load_video_model(ft / "video.pt")
    if extra.get("vision_hash") != vision_hash:
        raise CheckpointError(f"{ft / 'video.pt'} was fine-tuned on another V; rerun finetune_video force=true")
    if model.cfg.stride != w.stride:
        raise CheckpointError(f"{ft / 'video.pt'} predicts keyframes every {model.cfg.stride} steps but "
                              f"worldmodel.stride={w.stride}; rerun finetune_video force=true")
    model_hash = json.loads((ft / "metrics.json").read_text())["model_hash"]
    stride = w.stride

    def horizon(j: dict) -> int:
        length = len(latents[j["source_episode"]])
        return max(1, min(s.max_keyframes, math.ceil((length - 1) / stride)))

    firsts = first_frames(demos / "dataset", sorted({j["source_episode"] for j in todo})) \
        if model.cfg.grounding_channels and todo else {}

    def grounding(batch: list[dict]) -> torch.Tensor | None:
        if not model.cfg.grounding_channels:
            return None
        return torch.stack([instruction_maps(firsts[j["source_episode"]], j["instruction"],
                                             SCENES[TARGET_TASKS[j["source_task"]].scene], model.cfg.grid)
                            for j in batch])

    groups: dict[int, list[dict]] = {}
    for j in todo:
        groups.setdefault(horizon(j), []).append(j)
    bar = tqdm(total=len(todo), desc="synthesize")
    for k, group in sorted(groups.items()):
        for i in range(0, len(group), s.batch):
            batch = group[i:i + s.batch]
            z0 = torch.stack([latents[j["source_episode"]][0] for j in batch])
            lat = rollout(model, z0, [j["prompt"] for j in batch], keyframes=k, steps=w.sample_steps,
                          guidance=w.guidance, seed=batch[0]["seed"], grounding=grounding(batch))
            for j, lj in zip(batch, lat, strict=True):
                frames = {cam: to_uint8(vision.decode(lj[v])) for v, cam in enumerate(CAMERAS)}
                _save_rollout(cache / f"{j['id']}.npz", frames, lj.transpose(0, 1), j, critic)
                bar.update(1)
    bar.close()
    return model_hash


def _write_outputs(ctx: StageContext, jobs: list[dict], cache, model_hash: str | None, fps: int,
                   critic_limit: float) -> None:
    """The dataset of the kept rollouts, the manifests, previews, contact sheet and stats (both sources)."""
    c, s = ctx.cfg, ctx.cfg.synth
    source = c.synthesize.source

    records, kept = [], []
    for j in jobs:
        with np.load(cache / f"{j['id']}.npz") as z:
            score = json.loads(str(z["critic"]))
        rec = {**j, "source": source, "video_model_hash": model_hash, "critic": score,
               "kept": score["score"] >= c.critic.threshold}
        records.append(rec)
        if rec["kept"]:
            kept.append(rec)
    write_jsonl_atomic(ctx.out_dir / "all_rollouts.jsonl", records)

    def episodes():
        for r in kept:
            with np.load(cache / f"{r['id']}.npz") as z:
                yield Episode(task_name=r["source_task"], instruction=r["instruction"], seed=r["seed"], success=True,
                              images={cam: z[f"img_{cam}"] for cam in CAMERAS}, state=None, action=None,
                              roi={cam: z[f"roi_{cam}"] for cam in CAMERAS})

    if kept:
        write_dataset(episodes(), ctx.out_dir / "dataset", c.sim.image_size, repo_id="dreamfoca/synthetic", fps=fps,
                      with_action=False, with_roi=True, with_state=False, overwrite=True,
                      total=len(kept), desc="synthetic dataset")
    else:
        ctx.logger.warning("the critic kept no rollout; the synthetic dataset is empty")
        (ctx.out_dir / "dataset").mkdir(exist_ok=True)
    write_jsonl_atomic(ctx.out_dir / "episodes.jsonl", [
        {"episode_index": i, "source_episode": r["source_episode"], "source_task": r["source_task"],
         "instruction": r["instruction"], "prompt": r["prompt"], "source": source,
         "video_model_hash": r["video_model_hash"],
         "seed": r["seed"], "critic": r["critic"], "is_variation": r["is_variation"]} for i, r in enumerate(kept)])

    previews = ctx.out_dir / "previews"
    previews.mkdir(exist_ok=True)
    sheet_rows = []
    for r in records[: s.previews]:
        with np.load(cache / f"{r['id']}.npz") as z:
            frames = {cam: z[f"img_{cam}"] for cam in CAMERAS}
        write_preview_mp4(frames, previews / f"{r['id']}.mp4", fps)
        cols = min(8, len(frames["agentview"]))
        pick = np.linspace(0, len(frames["agentview"]) - 1, cols).round().astype(int)
        sheet_rows.append(np.concatenate([frames["agentview"][pick], frames["wrist"][pick]], axis=1))
    if sheet_rows:
        width = max(len(r) for r in sheet_rows)
        tiles = [t for r in sheet_rows for t in list(r) + [np.zeros_like(r[0])] * (width - len(r))]
        from PIL import Image
        grid = frame_grid(tiles, width)
        Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(
            ctx.out_dir / "contact_sheet.png")
    scores = [r["critic"]["score"] for r in records]
    write_json_atomic(ctx.out_dir / "synth_stats.json", {
        "rollouts": len(records), "kept": len(kept), "kept_fraction": len(kept) / max(1, len(records)),
        "threshold": c.critic.threshold, "mean_score": float(np.mean(scores)) if scores else 0.0,
        "mean_instruction": float(np.mean([r["critic"]["instruction"] for r in records])) if records else 0.0,
        "mean_consistency": float(np.mean([r["critic"]["consistency"] for r in records])) if records else 0.0,
        "variation_rollouts": sum(r["is_variation"] for r in records), "fps": fps, "source": source,
        "video_model_hash": model_hash, "critic_step_limit": critic_limit,
    })


def _needs(cfg) -> tuple[str, ...]:
    """Oracle videos come from the simulator: no video model to fine-tune."""
    base = ("pretrain", "demos", "annotate")
    return base if cfg.synthesize.source == "oracle" else (*base, "finetune_video")


register(Rule(
    name="synthesize", run=run, needs=("pretrain", "demos", "annotate", "finetune_video"), dynamic_needs=_needs,
    version="2",
    doc="action-free synthetic rollouts (the video model's, or the simulator's for synthesize.source=oracle) from "
        "real first frames and prompts, critic-filtered, as a LeRobot dataset",
    keys=("seed", "regime", "sim.image_size", "sim.max_steps", "synthesize.source", "synth.rollouts_per_episode",
          "synth.use_variations", "synth.max_keyframes", "worldmodel.stride", "worldmodel.sample_steps",
          "worldmodel.guidance", "critic.threshold"),
    runtime_keys=("synth.batch", "synth.previews"),
    outputs=("dataset", "episodes.jsonl", "all_rollouts.jsonl", "synth_stats.json", "contact_sheet.png", "previews"),
))
