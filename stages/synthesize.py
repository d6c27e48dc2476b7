"""Stage `synthesize`: action-free rollout videos from the fine-tuned video model, filtered by the critic.

Sources are the regime's real demos: each real first frame with its own prompt and with every prompt
variation whose source task it belongs to, N rollouts each; `synth.extra_starts` adds the first frames of
further demos outside the regime (their frame and initial state only, never their actions).
`synthesize.source=oracle` makes the same plan's videos with the simulator instead (`worldmodel.oracle`:
the demo's initial state, the scripted expert, a fresh style), the ceiling of a perfect world model; both
sources are scored, boxed and written identically. Every rollout is cached atomically as it is made (an
interrupted run resumes without duplicates); the LeRobot dataset of the kept videos is built at the end in
`dataset.partial` and renamed. Synthetic episodes carry `observation.roi.*` from the colour grounder, and each
kept video's row in `episodes.jsonl` the hand path it was made from where there is one (`hand_path`, the hand's
state per keyframe): the oracle's recorded path, or the plan of a video model whose track carries the hand.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from dreamfoca.annotate.caption import synthesis_prompt
from dreamfoca.artifacts import Annotations, Demos, FinetunedVideo, Pretrain
from dreamfoca.atomic import write_bytes_atomic, write_json_atomic, write_jsonl_atomic
from dreamfoca.data import grounder
from dreamfoca.data.lerobot_io import write_dataset
from dreamfoca.data.preview import frame_grid, write_preview_mp4
from dreamfoca.data.recording import Episode
from dreamfoca.data.regimes import extra_starts, regime_size
from dreamfoca.pipeline.config import ConfigError
from dreamfoca.pipeline.dag import Rule, StageContext, register
from dreamfoca.sim.env import CAMERAS, CONTROL_HZ
from dreamfoca.sim.instructions import parse_instruction
from dreamfoca.sim.tasks import SCENES, TARGET_TASKS, novel_tasks, novel_variations
from dreamfoca.vision.encoder import to_tensor, to_uint8
from dreamfoca.worldmodel.conditioning import RolloutInputs, described
from dreamfoca.worldmodel.critic import Critic
from dreamfoca.worldmodel.data import encoded_dataset, first_frames, first_states
from dreamfoca.worldmodel.decoding import decode_rollout
from dreamfoca.worldmodel.model import Sampling
from dreamfoca.worldmodel.oracle import oracle_video
from dreamfoca.worldmodel.train import rollout


def plan_jobs(rows: dict[int, dict], regime: list[int], variations: list[dict], n: int, seed: int,
              extra: dict[int, int] | None = None) -> list[dict]:
    """Deterministic list of rollouts: (source episode, instruction, prompt, sample index, seed). Each regime demo
    is rolled out with its own instruction, then with every variation of its task, in the given order (a
    variation marked `novel` names the novel task it is); then each extra start (`extra_starts`: episode ->
    the regime demo it borrows its described motion and length from, its `template_episode`) alike."""
    jobs = []
    extra = extra or {}
    for ep in [*regime, *extra]:
        row = rows[ep]
        borrowed = {"template_episode": extra[ep]} if ep in extra else {}
        prompts = [(row["task"], synthesis_prompt(row), None)]
        prompts += [(v["instruction"], synthesis_prompt(row, v["instruction"]), v.get("novel"))
                    for v in variations if v["source"] == row["task_name"]]
        for p_idx, (instruction, prompt, novel) in enumerate(prompts):
            for k in range(n):
                job_seed = seed * 1_000_003 + ep * 1009 + p_idx * 101 + k
                jobs.append({"id": f"ep{ep:05d}_p{p_idx}_s{k}", "source_episode": ep, "source_task": row["task_name"],
                             "instruction": instruction, "prompt": prompt, "sample": k, "seed": job_seed,
                             "is_variation": p_idx > 0, **({"novel_task": novel} if novel else {}), **borrowed})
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
    pre, demos = Pretrain(ctx.inputs["pretrain"], ctx.device), Demos(ctx.inputs["demos"])
    ann = Annotations(ctx.inputs["annotate"])
    regime = demos.regime(c.regime)
    latents = encoded_dataset(demos.dataset, pre.vision, pre.vision_hash, ctx.feature_cache)
    critic = Critic(Critic.calibrate([latents[i] for i in regime], c.worldmodel.stride))
    # novel tasks come after the annotated variations, so adding them leaves every other job's id and seed as is
    novel = novel_variations(novel_tasks(c.synth.novel_tasks))
    variations = [*(ann.variations if c.synth.use_variations else []), *novel]
    try:
        extra = extra_starts({r["episode_index"]: r["task_name"] for r in demos.rows}, regime,
                             c.synth.extra_starts or 0)
    except ValueError as e:
        raise ConfigError(str(e)) from e
    jobs = plan_jobs(ann.rows, regime, variations, c.synth.rollouts_per_episode, c.seed, extra)
    cache = ctx.out_dir / "rollouts"
    cache.mkdir(exist_ok=True)
    todo = [j for j in jobs if not (cache / f"{j['id']}.npz").exists()]
    ctx.logger.info("%d %s rollouts planned, %d cached, %d to generate", len(jobs), c.synthesize.source,
                    len(jobs) - len(todo), len(todo))
    if c.synthesize.source == "oracle":
        model_hash = None
        _oracle_rollouts(ctx, pre, demos, todo, critic, cache)
    else:
        model_hash = _worldmodel_rollouts(ctx, pre, demos, ann.rows, latents, jobs, critic, cache)
    _write_outputs(ctx, jobs, cache, model_hash, CONTROL_HZ // c.worldmodel.stride, critic.limit)


def _oracle_rollouts(ctx: StageContext, pre: Pretrain, demos: Demos, todo: list[dict], critic: Critic,
                     cache: Path) -> None:
    """The simulator's video of every job not cached yet: the source demo's initial state, the scripted expert."""
    c = ctx.cfg
    seeds = demos.seeds
    for j in tqdm(todo, desc="synthesize (oracle)"):
        frames, hand, success = oracle_video(j["source_task"], seeds[j["source_episode"]], j["instruction"],
                                             j["seed"], c.sim.image_size, c.sim.max_steps, c.worldmodel.stride,
                                             c.synth.max_keyframes)
        with torch.no_grad():
            lat = torch.stack([pre.vision.encode(to_tensor(frames[cam])) for cam in CAMERAS], dim=1)
        _save_rollout(cache / f"{j['id']}.npz", frames, lat, j, critic, expert_success=np.array(success),
                      hand_path=hand)


def _worldmodel_rollouts(ctx: StageContext, pre: Pretrain, demos: Demos, rows: dict[int, dict], latents,
                         jobs: list[dict], critic: Critic, cache: Path) -> str:
    """Roll the fine-tuned video model out for every job not cached yet; returns the model's hash. A model whose
    track regressor reads the described motion is told its source demo's (`rows`: the annotations), a variation
    too: the same expert style on another goal. A model whose track carries the hand caches each video's planned
    hand path beside it: the plan it was drawn along (`RolloutInputs.plan`).

    A batch shares one noise generator, so the batches are cut from the whole plan, never from what is left: a
    resumed run regenerates a partly cached batch whole and gives every video an uninterrupted run would."""
    s, w = ctx.cfg.synth, ctx.cfg.worldmodel
    model, model_hash = FinetunedVideo(ctx.inputs["finetune_video"]).load(pre.vision_hash, w.stride)
    model.to(ctx.device)
    vision, stride, sampling = pre.vision, w.stride, Sampling.from_cfg(ctx.cfg)

    def horizon(j: dict) -> int:
        length = len(latents[described(j)])
        return max(1, min(s.max_keyframes, math.ceil((length - 1) / stride)))

    apart = s.variation_guidance is not None  # variations batch apart when they have their own guidance weight
    groups: dict[tuple[int, bool, bool, bool], list[dict]] = {}
    for j in jobs:  # novel jobs and extra starts batch apart, so adding them leaves the other videos alone
        key = (horizon(j), "novel_task" in j, "template_episode" in j, apart and j["is_variation"])
        groups.setdefault(key, []).append(j)
    batches = [(k, group[i:i + s.batch]) for (k, *_), group in sorted(groups.items())
               for i in range(0, len(group), s.batch)]
    missing = {j["id"] for j in jobs if not (cache / f"{j['id']}.npz").exists()}
    batches = [(k, b) for k, b in batches if any(j["id"] in missing for j in b)]
    todo = [j for _, b in batches for j in b]
    firsts = first_frames(demos.dataset, sorted({j["source_episode"] for j in todo})) \
        if (model.cfg.grounding_channels or model.cfg.track or w.composite is not None) and todo else {}

    def first(j: dict, cam: str) -> torch.Tensor | None:
        return to_tensor(firsts[j["source_episode"]][cam][None])[0] if w.composite is not None else None

    states = first_states(demos.dataset, sorted({j["source_episode"] for j in todo})) if model.cfg.hand else {}
    inputs = RolloutInputs(model, firsts, states, rows)
    bar = tqdm(total=len(missing), desc="synthesize")
    for k, batch in batches:
        z0 = torch.stack([latents[j["source_episode"]][0] for j in batch])
        how = replace(sampling, guidance=s.variation_guidance) if apart and batch[0]["is_variation"] else sampling
        plan = inputs.plan(batch, z0, k)  # drawn along, and for a hand track cached beside each video
        lat = rollout(model, z0, [j["prompt"] for j in batch], keyframes=k, sampling=how, seed=batch[0]["seed"],
                      grounding=inputs.grounding(batch), gripper=inputs.gripper(batch), given_track=plan,
                      motion=inputs.motion(batch))
        hands = inputs.planned_hands(batch, z0, k, plan) if model.cfg.hand else [None] * len(batch)
        for j, lj, hand in zip(batch, lat, hands, strict=True):
            if j["id"] in missing:
                frames = {cam: to_uint8(decode_rollout(vision, lj[v], first(j, cam), w.composite))
                          for v, cam in enumerate(CAMERAS)}
                _save_rollout(cache / f"{j['id']}.npz", frames, lj.transpose(0, 1), j, critic,
                              **({} if hand is None else {"hand_path": hand}))
                bar.update(1)
    bar.close()
    return model_hash


def _write_outputs(ctx: StageContext, jobs: list[dict], cache: Path, model_hash: str | None, fps: int,
                   critic_limit: float) -> None:
    """The dataset of the kept rollouts, the manifests, previews, contact sheet and stats (both sources)."""
    records = _judge(ctx, jobs, cache, model_hash)
    kept = [r for r in records if r["kept"]]
    write_jsonl_atomic(ctx.out_dir / "all_rollouts.jsonl", records)
    _write_dataset(ctx, kept, cache, fps)
    _write_previews(ctx.out_dir, records[: ctx.cfg.synth.previews], cache, fps)
    novel = {}
    for r in records:  # the first two rollouts of each novel task, kept or not
        if "novel_task" in r and len(novel.setdefault(r["novel_task"], [])) < 2:
            novel[r["novel_task"]].append(r)
    if novel:
        _contact_sheet([r for rs in novel.values() for r in rs], cache, ctx.out_dir / "contact_sheet_novel.png")
    _write_stats(ctx, records, kept, model_hash, fps, critic_limit)


def _judge(ctx: StageContext, jobs: list[dict], cache: Path, model_hash: str | None) -> list[dict]:
    """Every job with its cached critic score and whether it clears critic.threshold."""
    records = []
    for j in jobs:
        with np.load(cache / f"{j['id']}.npz") as z:
            score = json.loads(str(z["critic"]))
        records.append({**j, "source": ctx.cfg.synthesize.source, "video_model_hash": model_hash, "critic": score,
                        "kept": score["score"] >= ctx.cfg.critic.threshold})
    return records


def _write_dataset(ctx: StageContext, kept: list[dict], cache: Path, fps: int) -> None:
    """`dataset/` (LeRobot, no actions or state, with boxes) and `episodes.jsonl`, one row per kept video (with
    its `hand_path` where its rollout cached one)."""
    def episodes():
        for r in kept:
            with np.load(cache / f"{r['id']}.npz") as z:
                yield Episode(task_name=r["source_task"], instruction=r["instruction"], seed=r["seed"], success=True,
                              images={cam: z[f"img_{cam}"] for cam in CAMERAS}, state=None, action=None,
                              roi={cam: z[f"roi_{cam}"] for cam in CAMERAS})

    if kept:
        write_dataset(episodes(), ctx.out_dir / "dataset", ctx.cfg.sim.image_size, repo_id="dreamfoca/synthetic",
                      fps=fps, with_action=False, with_roi=True, with_state=False, overwrite=True, total=len(kept),
                      desc="synthetic dataset")
    else:
        ctx.logger.warning("the critic kept no rollout; the synthetic dataset is empty")
        (ctx.out_dir / "dataset").mkdir(exist_ok=True)
    fields = ("source_episode", "source_task", "instruction", "prompt", "source", "video_model_hash", "seed", "critic",
              "is_variation")
    write_jsonl_atomic(ctx.out_dir / "episodes.jsonl",
                       [{"episode_index": i, **{k: r[k] for k in (*fields, "novel_task", "template_episode") if k in r},
                         **_hand_path(cache / f"{r['id']}.npz")} for i, r in enumerate(kept)])


def _hand_path(path: Path) -> dict:
    """{"hand_path": (1 + K) rows of the hand's x, y, z, finger gap in metres} of a cached rollout, or nothing
    where it holds none."""
    with np.load(path) as z:
        return {"hand_path": np.round(z["hand_path"].astype(float), 6).tolist()} if "hand_path" in z.files else {}


def _write_previews(out_dir: Path, records: list[dict], cache: Path, fps: int) -> None:
    """An mp4 per previewed rollout and their `contact_sheet.png`."""
    previews = out_dir / "previews"
    previews.mkdir(exist_ok=True)
    for r in records:
        with np.load(cache / f"{r['id']}.npz") as z:
            write_preview_mp4({cam: z[f"img_{cam}"] for cam in CAMERAS}, previews / f"{r['id']}.mp4", fps)
    _contact_sheet(records, cache, out_dir / "contact_sheet.png")


def _contact_sheet(records: list[dict], cache: Path, path: Path) -> None:
    """One row per rollout, agentview over wrist, 8 frames evenly spaced; nothing for no records."""
    sheet_rows = []
    for r in records:
        with np.load(cache / f"{r['id']}.npz") as z:
            frames = {cam: z[f"img_{cam}"] for cam in CAMERAS}
        cols = min(8, len(frames["agentview"]))
        pick = np.linspace(0, len(frames["agentview"]) - 1, cols).round().astype(int)
        sheet_rows.append(np.concatenate([frames["agentview"][pick], frames["wrist"][pick]], axis=1))
    if sheet_rows:
        width = max(len(r) for r in sheet_rows)
        tiles = [t for r in sheet_rows for t in list(r) + [np.zeros_like(r[0])] * (width - len(r))]
        grid = frame_grid(tiles, width)
        Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(path)


def _write_stats(ctx: StageContext, records: list[dict], kept: list[dict], model_hash: str | None, fps: int,
                 critic_limit: float) -> None:
    novel = list(dict.fromkeys(r["novel_task"] for r in records if "novel_task" in r))
    def mean(key: str) -> float:
        return float(np.mean([r["critic"][key] for r in records])) if records else 0.0

    write_json_atomic(ctx.out_dir / "synth_stats.json", {
        "rollouts": len(records), "kept": len(kept), "kept_fraction": len(kept) / max(1, len(records)),
        "threshold": ctx.cfg.critic.threshold, "mean_score": mean("score"), "mean_instruction": mean("instruction"),
        "mean_consistency": mean("consistency"), "variation_rollouts": sum(r["is_variation"] for r in records),
        "fps": fps, "source": ctx.cfg.synthesize.source, "video_model_hash": model_hash,
        "critic_step_limit": critic_limit,
        **({"extra_starts": {"rollouts": sum("template_episode" in r for r in records),
                             "kept": sum("template_episode" in r for r in kept)}}
           if any("template_episode" in r for r in records) else {}),
        **({"novel": {t: {"rollouts": sum(r.get("novel_task") == t for r in records),
                          "kept": sum(r.get("novel_task") == t for r in kept)} for t in novel}} if novel else {}),
    })


def _needs(cfg) -> tuple[str, ...]:
    """Oracle videos come from the simulator: no video model to fine-tune."""
    base = ("pretrain", "demos", "annotate")
    return base if cfg.synthesize.source == "oracle" else (*base, "finetune_video")


# how the video model is sampled and its frames decoded: the simulator's videos read none of it
SAMPLING_KEYS = (*Sampling.keys(), "worldmodel.composite", "synth.variation_guidance")


def _sampling_keys(cfg) -> tuple[str, ...]:
    return () if cfg.synthesize.source == "oracle" else SAMPLING_KEYS


def _check_plan(cfg) -> None:
    """synth.extra_starts must fit in the demos outside the regime (`demos.episodes_per_task` per task)."""
    k, per_task = cfg.synth.extra_starts, cfg.demos.episodes_per_task
    spare = per_task - regime_size(cfg.regime, per_task)
    if k is not None and not 0 < k <= spare:
        raise ConfigError(f"synth.extra_starts={k}: regime {cfg.regime} leaves {spare} of the "
                          f"{per_task} demos per task outside it; set 1..{spare}, or null for none")


register(Rule(
    name="synthesize", run=run, needs=("pretrain", "demos", "annotate", "finetune_video"), dynamic_needs=_needs,
    dynamic_keys=_sampling_keys, version="3",
    doc="action-free synthetic rollouts (the video model's, or the simulator's for synthesize.source=oracle) from "
        "real first frames and prompts, critic-filtered, as a LeRobot dataset",
    keys=("seed", "regime", "sim.image_size", "sim.max_steps", "synthesize.source", "synth.rollouts_per_episode",
          "synth.use_variations", "synth.novel_tasks", "synth.extra_starts", "synth.max_keyframes", "worldmodel.stride",
          "critic.threshold"),
    runtime_keys=("synth.batch", "synth.previews"), check=_check_plan,
    outputs=("dataset", "episodes.jsonl", "all_rollouts.jsonl", "synth_stats.json", "contact_sheet.png", "previews"),
))
