"""Colour grounder vs simulator segmentation on real recorded episodes of every target task.

    python bench/grounder_iou.py [--seeds 5] [--seed-start 2000] [--no-codec] [--no-objects] [--out grounder.json]

For each task and seed it records the scripted expert's episode (`record_episode`: frames and the
simulator's interaction boxes) and grounds every frame with `dreamfoca.data.grounder.track_boxes`. It
reports, per camera and per task, the fraction of frames with IoU(grounder box, simulator box) >= 0.5
(target: >= 0.9 of all frames, and per camera), the mean IoU, the same fraction for the per-frame
`interaction_box`, and ms per frame.

Two conditions: `render` (frames as rendered) and `codec` (each episode's frames encoded and decoded
the way a LeRobot dataset stores them: AV1 via libsvtav1, yuv420p, crf 30, gop 2), which is what a
video model trained on such datasets sees and reproduces. Unless `--no-objects`, each episode is
replayed to get per-object segmentation and each object's detection is scored too: box IoU >= 0.5 and
centroid within 2 px, over frames where the object shows at least 12 pixels.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dreamfoca.data.grounder import CLASSES, box_iou, detect, interaction_box, locate, track_boxes  # noqa: E402
from dreamfoca.data.recording import Episode, record_episode  # noqa: E402
from dreamfoca.sim.env import CAMERAS, TabletopEnv  # noqa: E402
from dreamfoca.sim.regions import box_from_mask  # noqa: E402
from dreamfoca.sim.tasks import TARGET_TASKS  # noqa: E402

MIN_OBJECT_PIXELS = 12
CENTROID_TOL_PX = 2.0


def codec_roundtrip(frames: np.ndarray, fps: int = 10) -> np.ndarray:
    """Encode (T, H, W, 3) frames to AV1 in memory with LeRobot's default settings and decode them back."""
    import av

    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        stream = out.add_stream("libsvtav1", fps, options={"g": "2", "crf": "30"})
        stream.pix_fmt = "yuv420p"
        stream.height, stream.width = frames.shape[1:3]
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
        out.mux(stream.encode())
    buf.seek(0)
    with av.open(buf) as container:
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    if decoded.shape != frames.shape:
        raise RuntimeError(f"codec round trip changed the shape {frames.shape} -> {decoded.shape}")
    return decoded


def codec_available() -> bool:
    try:
        codec_roundtrip(np.zeros((2, 64, 64, 3), np.uint8))
        return True
    except Exception as e:  # any failure (no PyAV, no encoder) means: skip this condition
        print(f"codec condition skipped: {type(e).__name__}: {e}")
        return False


def object_masks(env: TabletopEnv, ep: Episode) -> dict[str, dict[str, np.ndarray]]:
    """Replay the episode's actions and segment each camera: cam -> object -> (T, H, W) bool masks.

    The physics is deterministic, so the replay reproduces the recorded frames (checked)."""
    body_of_geom = env.model.geom_bodyid
    names = [o.name for o in env.scene_objects]
    ids = {n: env.model.body(n).id for n in names}
    out: dict[str, dict[str, list]] = {c: {n: [] for n in names} for c in CAMERAS}
    env.compute_regions = False
    obs, _ = env.reset(seed=ep.seed)
    for t in range(len(ep)):
        for c in CAMERAS:
            if not np.array_equal(obs["pixels"][c], ep.images[c][t]):
                raise RuntimeError(f"replay of {ep.task_name} seed {ep.seed} diverged at step {t}")
            seg = env.segment_camera(c)
            is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
            body = np.where(is_geom, body_of_geom[np.clip(seg[..., 0], 0, None)], -1)
            for n in names:
                out[c][n].append(body == ids[n])
        obs, *_ = env.step(ep.action[t])
    return {c: {n: np.stack(v) for n, v in d.items()} for c, d in out.items()}


def score_objects(frames: np.ndarray, masks: dict[str, np.ndarray], camera: str, rows: dict) -> None:
    """Accumulate per-object box IoU and centroid error where the object is clearly visible."""
    h, w = frames.shape[1:3]
    for t, frame in enumerate(frames):
        dets = detect(frame, camera)
        for name, m in masks.items():
            if m[t].sum() < MIN_OBJECT_PIXELS:
                continue
            ys, xs = np.nonzero(m[t])
            gt_c = np.array([(xs.mean() + 0.5) / w, (ys.mean() + 0.5) / h])
            # which instance: the one nearest the true centroid (identity by side is scored by the boxes)
            if name.startswith("yellow_cube"):
                cands = dets["yellow_cube"]
                d = min(cands, key=lambda x: np.hypot(*(np.array(x.centroid) - gt_c))) if cands else None
            else:
                d = locate(frame, name, camera, detections=dets)
            r = rows.setdefault(name.rsplit("_", 1)[0] if name.startswith("yellow") else name, [0, 0, 0])
            r[0] += 1
            if d is not None:
                r[1] += box_iou(d.box, box_from_mask(m[t])) >= 0.5
                r[2] += np.hypot(*((np.array(d.centroid) - gt_c) * (w, h))) <= CENTROID_TOL_PX


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="episodes per task (~50 frames each per camera)")
    ap.add_argument("--seed-start", type=int, default=2000)
    ap.add_argument("--no-codec", action="store_true", help="skip the AV1 round-trip condition")
    ap.add_argument("--no-objects", action="store_true", help="skip per-object scoring (needs a replay)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    conditions = ["render"] + ([] if args.no_codec or not codec_available() else ["codec"])
    seeds = range(args.seed_start, args.seed_start + args.seeds)
    ious: dict = {}  # (cond, cam, task) -> list of tracked IoUs
    frame_ok: dict = {}  # (cond, cam, task) -> list of per-frame interaction_box IoU >= 0.5
    secs: dict = {c: [0.0, 0] for c in conditions}
    objects: dict = {(c, cam): {} for c in conditions for cam in CAMERAS}
    t0 = time.time()
    for name, task in TARGET_TASKS.items():
        env = TabletopEnv(name)
        for seed in seeds:
            ep = record_episode(env, seed)
            named = list(env.named_bodies)
            masks = None if args.no_objects else object_masks(env, ep)
            for cond in conditions:
                for cam in CAMERAS:
                    frames = ep.images[cam] if cond == "render" else codec_roundtrip(ep.images[cam])
                    t = time.perf_counter()
                    boxes = track_boxes(frames, named, cam, task)
                    secs[cond][0] += time.perf_counter() - t
                    secs[cond][1] += len(frames)
                    ious.setdefault((cond, cam, name), []).extend(
                        box_iou(b, g) for b, g in zip(boxes, ep.roi[cam], strict=True))
                    frame_ok.setdefault((cond, cam, name), []).extend(
                        box_iou(interaction_box(f, named, cam, task), g) >= 0.5
                        for f, g in zip(frames, ep.roi[cam], strict=True))
                    if masks is not None:
                        score_objects(frames, masks[cam], cam, objects[(cond, cam)])
    report: dict = {"seeds": list(seeds), "conditions": {}}
    for cond in conditions:
        print(f"\n== {cond}: IoU(grounder, simulator) per camera and task "
              f"({secs[cond][0] / max(secs[cond][1], 1) * 1e3:.2f} ms/frame for track_boxes)")
        print(f"{'camera':10s} {'task':34s} {'frames':>6s} {'IoU>=.5':>8s} {'meanIoU':>8s} {'per-frame':>9s}")
        rows: dict = {}
        for cam in CAMERAS:
            for name in TARGET_TASKS:
                v = np.array(ious[(cond, cam, name)])
                pf = float(np.mean(frame_ok[(cond, cam, name)]))
                rows[f"{cam}/{name}"] = {"frames": len(v), "frac_iou_ge_0.5": float(np.mean(v >= 0.5)),
                                         "mean_iou": float(v.mean()), "frac_per_frame_api": pf}
                print(f"{cam:10s} {name:34s} {len(v):6d} {np.mean(v >= 0.5):8.3f} {v.mean():8.3f} {pf:9.3f}")
        summary = {}
        for cam in (*CAMERAS, "all"):
            v = np.concatenate([ious[(cond, c, n)] for c in CAMERAS if cam in (c, "all") for n in TARGET_TASKS])
            pf = np.concatenate([frame_ok[(cond, c, n)] for c in CAMERAS if cam in (c, "all") for n in TARGET_TASKS])
            summary[cam] = {"frames": len(v), "frac_iou_ge_0.5": float(np.mean(v >= 0.5)),
                            "mean_iou": float(v.mean()), "frac_per_frame_api": float(np.mean(pf))}
            print(f"{cam:10s} {'OVERALL':34s} {len(v):6d} {np.mean(v >= 0.5):8.3f} {v.mean():8.3f} {np.mean(pf):9.3f}")
        met = all(s["frac_iou_ge_0.5"] >= 0.9 for s in summary.values())
        print(f"target IoU>=0.5 on >=90% of frames (overall and per camera): {'met' if met else 'NOT met'}")
        obj = {}
        if not args.no_objects:
            print(f"per-object detection (frames showing >= {MIN_OBJECT_PIXELS} px): box IoU>=.5 / centroid<="
                  f"{CENTROID_TOL_PX:g}px")
            for cam in CAMERAS:
                parts = []
                for cls in CLASSES:
                    if cls == "gripper" or cls not in objects[(cond, cam)]:
                        continue
                    n, ok_box, ok_c = objects[(cond, cam)][cls]
                    obj[f"{cam}/{cls}"] = {"frames": n, "frac_box_iou_ge_0.5": ok_box / n, "frac_centroid_ok": ok_c / n}
                    parts.append(f"{cls} {ok_box / n:.3f}/{ok_c / n:.3f} (n={n})")
                print(f"  {cam:10s} " + ", ".join(parts))
        report["conditions"][cond] = {"per_task": rows, "summary": summary, "target_met": met,
                                      "ms_per_frame": secs[cond][0] / max(secs[cond][1], 1) * 1e3, "objects": obj}
    print(f"\ntotal {time.time() - t0:.0f}s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
