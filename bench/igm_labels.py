"""How good the pseudo-labels behind each IGM cell of an ablation were: per cell, the labelled videos' source, the
share whose labels replay to their instruction in the simulator, the labels' mean hand speed against the real
demos' recorded speed, and the held-out action error of the IDM that labelled them, beside the cell's success.

Reads what the stages already wrote (the ablation's `cells.json`, each IGM policy's and IDM's `metrics.json`, the
demos' dataset); trains and evaluates nothing.

    python bench/igm_labels.py --outputs /work/quick_outputs \\
        --cells docs/results/ablate_quick_regime10_seeds3_oracle_cells.json \\
        --out docs/results/igm_labels_quick_regime10_seeds3.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _bench  # noqa: F401  (puts the checkout on sys.path, offline)
import numpy as np

from dreamfoca.artifacts import Artifact, Demos
from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.lerobot_io import open_dataset
from dreamfoca.pipeline.dag import done_record


def recorded_speed(demos: Demos, regime: int) -> float:
    """Mean hand speed (|a_xyz|, per control step) of the regime's real demos: what a faithful label matches."""
    ds = open_dataset(demos.dataset, check_videos=False)
    actions = np.asarray(ds.hf_dataset["action"], dtype=np.float32)
    episodes = np.asarray(ds.hf_dataset["episode_index"])
    keep = np.isin(episodes, demos.regime(regime))
    return float(np.linalg.norm(actions[keep, :3], axis=1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--outputs", type=Path, required=True)
    ap.add_argument("--cells", type=Path, required=True, help="an ablation's cells.json")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    rows, speeds = [], {}
    for cell in json.loads(args.cells.read_text()):
        if not cell["policy_dir"].startswith("igm/"):
            continue
        policy = args.outputs / cell["policy_dir"]
        m = Artifact(policy).json("metrics.json")
        upstream = {k: Path(v) for k, v in done_record(policy)["upstream"].items()}
        idm = Artifact(upstream["idm"]).json("metrics.json")
        demos_dir = upstream["demos"]
        if (demos_dir, cell["regime"]) not in speeds:
            speeds[demos_dir, cell["regime"]] = recorded_speed(Demos(demos_dir), cell["regime"])
        replay = m["replay_consistency"]
        rows.append({
            "method": cell["method"], "seed": cell["seed"], "regime": cell["regime"],
            "pseudo_source": m["pseudo_source"],
            "video_source": cell["overrides"].get("synthesize.source", "worldmodel")
            if m["pseudo_source"] != "real" else "real demos",
            "success": cell["successes"] / cell["trials"],
            "videos": replay["videos"], "replay_achieved": replay["achieved"],
            "replay_share": replay["achieved"] / max(replay["videos"], 1),
            "mean_label_speed": m["mean_pseudo_speed"],
            "recorded_demo_speed": speeds[demos_dir, cell["regime"]],
            "idm_heldout_real": idm["heldout_real"],
            "labels": m["labels"],
            # the idm stage measures the labellings that read frames alone; plan labels follow each video's own plan
            "idm_heldout_oracle_video_labels": idm["heldout_labels"].get(m["labels"], {}).get("oracle_video_labels"),
            "policy_dir": cell["policy_dir"], "idm_dir": str(upstream["idm"].relative_to(args.outputs.resolve())),
        })
    write_json_atomic(args.out, {"cells": str(args.cells), "igm_cells": rows})
    for r in rows:
        print(f"{r['method']:>11} seed {r['seed']}: {r['video_source']:>10} replay {r['replay_achieved']:>3} / "
              f"{r['videos']:<3} speed {r['mean_label_speed']:.3f} (demos {r['recorded_demo_speed']:.3f})  "
              f"success {r['success']:.3f}")


if __name__ == "__main__":
    main()
