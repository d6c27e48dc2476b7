"""How low the hand goes: the IDM's state reader on real, blurred and generated frames, against the true height.

Replay consistency fails when the labelled hand closes above the cube. That is either the video (the world model's
hand stops short) or the reader (it misreads a smeared hand). This separates the two, on the regime's IDM and
video model, for two sets of episodes: the IDM's fresh held-out expert episodes, and the regime's own demos
(re-recorded from their seeds: the scripted expert is deterministic), `--per-task` of each task. Per set:

- `frames`: the reader on each episode's keyframes (every `worldmodel.stride` control steps, at most
  `synth.max_keyframes`), real, and Gaussian-blurred by each `--blur` sigma (px, `frames.gaussian_blur`);
- `rollout` / `rollout_recorded_track`: on the video model's rollout from the real first frame (its track
  regressor's track, or the episode's recorded one), decoded and re-encoded as `synthesize` writes them;
- `recorded_track_generated_wrist` / `recorded_track_generated_agentview`: that rollout's one view beside the other
  view's real frames, so each view's share of the misreading shows;
- `one_chunk`: on one chunk predicted from the real frame `--before` keyframes before the first grasp's bottom,
  along the recorded track.

Each reports the mean |read − true| height (cm) over keyframes and the mean over episodes of the lowest read
height, beside the lowest true one; `one_chunk` the read height at the bottom's keyframe. Writes nothing into
the outputs tree.

    python bench/hand_depth.py --outputs /work/quick_outputs --profile quick --regime 10 \\
        --out docs/results/hand_depth.json [key=value ...] [idm.blur=3]
"""

from __future__ import annotations

import time
from pathlib import Path

import _bench
import numpy as np
import torch

import stages  # noqa: F401  (registers the stages' rules)
from dreamfoca.annotate.caption import conditioning_prompt
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.artifacts import Demos, FinetunedVideo, IDMArtifact, Pretrain
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.frames import gaussian_blur
from dreamfoca.data.heldout import heldout_episodes
from dreamfoca.data.recording import record_episode
from dreamfoca.pipeline.cli import stage_dir
from dreamfoca.pipeline.config import training_seed
from dreamfoca.sim.env import CAMERAS, TabletopEnv
from dreamfoca.sim.tasks import TARGET_TASKS
from dreamfoca.vision.encoder import to_uint8
from dreamfoca.worldmodel.grounding import episode_maps
from dreamfoca.worldmodel.model import Sampling
from dreamfoca.worldmodel.track import motion_features, track_points
from dreamfoca.worldmodel.train import rollout


def demo_episodes(demos: Demos, regime: int, per_task: int, image_size: int, max_steps: int) -> list:
    """The regime's first `per_task` demos of each task, re-recorded from their seeds, as (episode, prompt,
    sections)."""
    annotator, out, count = GroundedAnnotator(), [], {}
    for i in demos.regime(regime):
        row = demos.rows[i]
        if count.get(row["task_name"], 0) >= per_task:
            continue
        count[row["task_name"]] = count.get(row["task_name"], 0) + 1
        ep = record_episode(TabletopEnv(row["task_name"], image_size=image_size, max_steps=max_steps), row["seed"])
        sections = annotator.annotate(TARGET_TASKS[row["task_name"]], row["seed"], ep.state, ep.action)
        out.append((ep, conditioning_prompt(ep.instruction, sections), sections))
    return out


def summary(errors: list[float], lowest: list[float], true_lowest: list[float]) -> dict:
    return {"episodes": len(errors), "mean_abs_error_cm": round(100 * float(np.mean(errors)), 2),
            "lowest_read_cm": round(100 * float(np.mean(lowest)), 2),
            "lowest_true_cm": round(100 * float(np.mean(true_lowest)), 2)}


def main() -> None:
    ap = _bench.tree_parser(__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--per-task", type=int, default=2, help="demos per task in the training-demo set")
    ap.add_argument("--blur", type=float, nargs="+", default=[1.0, 2.0], help="blur sigmas (px) of real frames")
    ap.add_argument("--before", type=int, default=2, help="keyframes between the one chunk's start and the bottom")
    ap.add_argument("overrides", nargs="*", help="more key=value config overrides, as for runner.py")
    args = ap.parse_args()
    c, pairs = _bench.bench_config(args.overrides, profile=args.profile, regime=args.regime)
    igm = ["stage=igm", *[f"{k}={v}" for k, v in pairs.items()]]
    dirs = {s: stage_dir(igm, s, args.outputs) for s in ("pretrain", "demos", "idm", "finetune_video")}
    missing = [str(d) for d in dirs.values() if not (d / "done.json").exists()]
    if missing:
        raise SystemExit(f"not built yet: {', '.join(missing)}; run those stages with the same overrides first")
    pre = Pretrain(dirs["pretrain"])
    vision, w = pre.vision, c.worldmodel
    idm, _ = IDMArtifact(dirs["idm"]).load(pre.vision_hash)
    model, _ = FinetunedVideo(dirs["finetune_video"]).load(pre.vision_hash, w.stride)
    model.eval()
    stride, seed, sampling = w.stride, training_seed(c), Sampling.from_cfg(c)
    start = time.time()

    def read(keyframes: torch.Tensor) -> np.ndarray:
        """(K, views, C, h, w) -> the read hand height (K,) in metres."""
        return idm.predict_state(torch.stack([keyframes, keyframes], 1))[:, 2].numpy()

    def encode(frames: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.stack([vision.encode_uint8(frames[cam]) for cam in CAMERAS], 1)

    def generated(lat: torch.Tensor) -> torch.Tensor:
        """A rollout's latents (views, 1 + K, C, h, w), decoded to uint8 and encoded again."""
        return torch.stack([vision.encode_uint8(to_uint8(vision.decode(lat[v]))) for v in range(len(CAMERAS))], 1)

    sets = {"heldout": heldout_episodes(list(TARGET_TASKS), c.idm.heldout_per_task, w.heldout_seed_start,
                                        c.sim.image_size, c.sim.max_steps),
            "training_demos": demo_episodes(Demos(dirs["demos"]), c.regime, args.per_task, c.sim.image_size,
                                            c.sim.max_steps)}
    result: dict = {"profile": args.profile, "regime": args.regime, "overrides": args.overrides,
                    "idm_dir": str(dirs["idm"].relative_to(args.outputs)),
                    "finetune_video_dir": str(dirs["finetune_video"].relative_to(args.outputs)),
                    "stride": stride, "before": args.before, "sets": {}}
    for name, episodes in sets.items():
        rows: dict[str, tuple[list, list, list]] = {}
        chunk: list[tuple[float, float]] = []
        for i, (ep, prompt, sections) in enumerate(episodes):
            k = min(c.synth.max_keyframes, (len(ep) - 1) // stride)
            idx = np.arange(k + 1) * stride
            true = ep.state[idx, 2]
            frames = {cam: ep.images[cam][idx] for cam in CAMERAS}
            real = encode(frames)
            maps = episode_maps(ep, ep.instruction, real.shape[-1])[None]
            hand = model.cfg.hand  # a hand track starts from, and records, the hand's state too
            motion = motion_features(sections)[None] if model.cfg.motion else None  # the episode's described style
            grip0 = track_points(frames[CAMERAS[0]][:1], ep.state[idx[:1]] if hand else None)
            recorded = track_points(frames[CAMERAS[0]][1:], ep.state[idx[1:]] if hand else None)[None]
            variants = {"frames_real": real}
            for sigma in args.blur:
                variants[f"frames_blur{sigma:g}"] = encode({cam: np.stack([gaussian_blur(x, sigma) for x in f])
                                                            for cam, f in frames.items()})
            for key, given in (("rollout", None), ("rollout_recorded_track", recorded)):
                lat = rollout(model, real[:1], [prompt], keyframes=k, sampling=sampling, seed=seed + i,
                              grounding=maps, gripper=grip0, given_track=given, motion=motion)[0]
                variants[key] = generated(lat)
            drawn = variants["rollout_recorded_track"]
            for v, cam in enumerate(CAMERAS):  # one generated view beside the other's real frames
                variants[f"recorded_track_generated_{cam}"] = torch.stack(
                    [drawn[:, u] if u == v else real[:, u] for u in range(len(CAMERAS))], 1)
            for key, kf in variants.items():
                z = read(kf)
                row = rows.setdefault(key, ([], [], []))
                row[0].append(float(np.abs(z - true).mean()))
                row[1].append(float(z.min()))
                row[2].append(float(true.min()))
            bottom = int(np.argmin(ep.state[: len(ep) // 2 + 20, 2]))  # the first grasp's bottom
            t0 = bottom - args.before * stride
            if t0 < 0:
                continue
            cidx = np.minimum(t0 + np.arange(model.cfg.keyframes + 1) * stride, len(ep) - 1)
            cframes = {cam: ep.images[cam][cidx] for cam in CAMERAS}
            # the recorded track: the regressor reads the time since the episode's first frame, which a chunk
            # started mid-episode is not
            ctrack = track_points(cframes[CAMERAS[0]][1:], ep.state[cidx[1:]] if hand else None)[None]
            lat = rollout(model, encode({cam: f[:1] for cam, f in cframes.items()}), [prompt],
                          keyframes=model.cfg.keyframes, sampling=sampling, seed=seed + i, grounding=maps,
                          gripper=track_points(cframes[CAMERAS[0]][:1], ep.state[cidx[:1]] if hand else None),
                          given_track=ctrack)[0]
            chunk.append((float(read(generated(lat))[args.before]), float(ep.state[bottom, 2])))
        result["sets"][name] = {key: summary(*row) for key, row in rows.items()}
        result["sets"][name]["one_chunk"] = {
            "episodes": len(chunk), "read_at_bottom_cm": round(100 * float(np.mean([a for a, _ in chunk])), 2),
            "true_bottom_cm": round(100 * float(np.mean([b for _, b in chunk])), 2)}
    result["seconds"] = round(time.time() - start, 1)
    write_json_atomic(args.out, result)
    for name, rows in result["sets"].items():
        for key, r in rows.items():
            print(f"{name:15s} {key:24s} {r}")


if __name__ == "__main__":
    main()
