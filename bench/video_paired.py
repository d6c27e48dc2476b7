"""Two video models' gripper-located shares compared on the same episodes, from two `bench/video_quality.py`
results: the paired difference (A - B) of the per-episode share, its mean over tasks, with a 95 % bootstrap
interval stratified by task (`eval.paired`, as the ablation compares policies on shared trials).

Each side is a result file and a model in it (`finetuned`, `base`, `copy_first_frame`), so one file's fine-tuned
model can be set against another's, or against its own base. The two must have been measured on episodes in
common (the same tasks, heldout seeds and `--on`); only those are compared.

    python bench/video_paired.py docs/results/A.json docs/results/B.json --out docs/results/A_vs_B.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _bench

from dreamfoca.atomic import write_json_atomic


def episode_shares(result: dict, model: str, source: Path) -> dict[tuple[int, str, int], float]:
    """`model`'s per-episode located shares of a video_quality result as paired trials (one stratum per task)."""
    if "episode_ids" not in result:
        raise SystemExit(f"error: {source} lists no episodes; rerun bench/video_quality.py to write them")
    shares = result["gripper_located_per_episode"]
    if model not in shares:
        raise SystemExit(f"error: {source} has no model {model!r}; it has {sorted(shares)}")
    return _bench.episode_trials(result["episode_ids"], shares[model])


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--model-a", default="finetuned")
    ap.add_argument("--model-b", default="finetuned")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    results = {}
    for side in ("a", "b"):
        path = getattr(args, side)
        if not path.is_file():
            raise SystemExit(f"error: no result file {path}; write it with bench/video_quality.py --out {path}")
        results[side] = json.loads(path.read_text())
    if results["a"].get("episodes") != results["b"].get("episodes"):
        raise SystemExit(f"error: {args.a} is on {results['a'].get('episodes')} episodes and {args.b} on "
                         f"{results['b'].get('episodes')}; compare results measured with the same --on")
    a = episode_shares(results["a"], args.model_a, args.a)
    b = episode_shares(results["b"], args.model_b, args.b)
    shared = sorted(set(a) & set(b))
    if not shared:
        raise SystemExit(f"error: {args.a} and {args.b} share no episodes; measure both with the same "
                         "--heldout-per-task, tasks and seeds")
    def task_mean(t: dict) -> float:
        by_task: dict[str, list[float]] = {}
        for k in shared:
            by_task.setdefault(k[1], []).append(t[k])
        return round(sum(sum(v) / len(v) for v in by_task.values()) / len(by_task), 4)

    out = {"a": {"file": str(args.a), "model": args.model_a, "located": task_mean(a)},
           "b": {"file": str(args.b), "model": args.model_b, "located": task_mean(b)},
           **_bench.paired_episodes(a, b)}
    write_json_atomic(args.out, out)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
