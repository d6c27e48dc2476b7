"""Annotate every episode of a LeRobot dataset and derive the conditioning prompts.

Output rows (`annotations.jsonl`): episode index, task (instruction), task name, the seven sections, the
canonical description text, the conditioning prompt, backend and model. The file is written once, atomically,
after every episode succeeded; the VLM backend's per-episode cache makes a rerun resume.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dreamfoca.annotate.caption import conditioning_prompt, synthesis_prompt, validate_variation
from dreamfoca.annotate.grounded import GroundedAnnotator
from dreamfoca.annotate.openai_backend import AnnotationError, OpenAIAnnotator, sample_indices
from dreamfoca.annotate.sections import render_sections
from dreamfoca.data.lerobot_io import IMAGE_KEY, numeric_column, open_dataset
from dreamfoca.sim.env import CAMERAS
from dreamfoca.sim.tasks import ALL_TASKS

PROMPT_PATH = Path(__file__).resolve().parents[2] / "prompts" / "structured_annotation.md"
_DECODE_LOCK = threading.Lock()  # LeRobot's video decoders are not thread-safe; only the HTTP calls overlap


def system_prompt() -> str:
    return PROMPT_PATH.read_text()


def _episode_bounds(ds) -> list[tuple[int, int]]:
    return [(int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in ds.meta.episodes]


def content_hash(instruction: str, state: np.ndarray, action: np.ndarray | None,
                 frames: dict[str, list[np.ndarray]]) -> str:
    """Identity of an episode's content for the annotation cache (independent of its index or path)."""
    h = hashlib.sha256(instruction.encode())
    h.update(np.ascontiguousarray(state).tobytes())
    if action is not None:
        h.update(np.ascontiguousarray(action).tobytes())
    for cam in sorted(frames):
        for f in frames[cam]:
            h.update(np.ascontiguousarray(f).tobytes())
    return h.hexdigest()


def _frames(ds, indices: list[int]) -> dict[str, list[np.ndarray]]:
    out: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    for i in indices:
        with _DECODE_LOCK:
            item = ds[i]
        for c in CAMERAS:
            img = item[IMAGE_KEY.format(c)].numpy().transpose(1, 2, 0)
            out[c].append((img * 255).round().clip(0, 255).astype(np.uint8))
    return out


def annotate_dataset(dataset_root: Path, sidecar: list[dict] | None, annotator: GroundedAnnotator | OpenAIAnnotator,
                     concurrency: int = 1, log: Callable[[str], None] | None = None) -> list[dict]:
    """One row per episode, in episode order. Raises AnnotationError if any episode cannot be annotated."""
    ds = open_dataset(dataset_root, required=["observation.state"], check_videos=annotator.name == "openai")
    bounds = _episode_bounds(ds)
    has_action = "action" in ds.features
    by_index = {r["episode_index"]: r for r in sidecar or []}
    fps = int(ds.fps)
    task_names = {int(i): str(name) for name, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}

    states, task_index = numeric_column(ds, "observation.state"), numeric_column(ds, "task_index")
    actions = numeric_column(ds, "action") if has_action else None

    def one(ep: int) -> dict:
        start, end = bounds[ep]
        instruction = task_names[int(task_index[start])]
        state = states[start:end]
        action = actions[start:end] if actions is not None else None
        row = by_index.get(ep, {})
        if annotator.name == "grounded":
            if "task_name" not in row or row["task_name"] not in ALL_TASKS or action is None:
                raise AnnotationError(
                    f"episode {ep}: annotator=grounded needs a suite episode (task name and seed in episodes.jsonl, "
                    f"and actions); for other datasets use annotate.annotator=openai")
            sections = annotator.annotate(ALL_TASKS[row["task_name"]], int(row["seed"]), state, action, fps)
        else:
            frames = _frames(ds, [start + i for i in sample_indices(end - start, annotator.cfg.frames)])
            sections = annotator.annotate(f"episode {ep}", instruction, content_hash(instruction, state, action,
                                                                                      frames), frames)
        return {"episode_index": ep, "task": instruction, "task_name": row.get("task_name", ""),
                "sections": sections, "description": render_sections(sections),
                "conditioning_prompt": conditioning_prompt(instruction, sections),
                "backend": annotator.name, "model": annotator.model}

    # every episode is attempted (and cached) even when some fail, then all failures are reported together
    results: dict[int, dict] = {}
    errors: list[str] = []
    def collect(ep: int, fn) -> None:
        try:
            results[ep] = fn()
        except AnnotationError as e:
            errors.append(str(e))

    if concurrency <= 1:
        for ep in tqdm(range(len(bounds)), desc="annotate"):
            collect(ep, lambda ep=ep: one(ep))
    else:
        with ThreadPoolExecutor(max_workers=concurrency) as pool:
            futures = {pool.submit(one, ep): ep for ep in range(len(bounds))}
            for fut in tqdm(as_completed(futures), total=len(futures), desc="annotate"):
                collect(futures[fut], fut.result)
    if errors:
        raise AnnotationError(f"{len(errors)} of {len(bounds)} episodes could not be annotated (the others are "
                              f"cached; rerun to retry only these):\n" + "\n".join(sorted(errors)))
    rows = [results[ep] for ep in range(len(bounds))]
    if log:
        log(f"annotated {len(rows)} episodes with {annotator.name} ({annotator.model})")
    return rows


def variation_prompts(variations: list[dict], rows: list[dict]) -> list[dict]:
    """For each variation, the conditioning prompt on every real episode of its source task."""
    out = []
    for i, v in enumerate(variations):
        if not isinstance(v, dict) or set(v) != {"source", "instruction"}:
            raise ValueError(f"annotate.prompt_variations[{i}] must be {{source: TASK, instruction: TEXT}}, got {v!r}")
        validate_variation(v["source"], v["instruction"])
        episodes = [{"episode_index": r["episode_index"],
                     "conditioning_prompt": synthesis_prompt(r, v["instruction"])}
                    for r in rows if r["task_name"] == v["source"]]
        out.append({"source": v["source"], "instruction": v["instruction"], "episodes": episodes})
    return out

