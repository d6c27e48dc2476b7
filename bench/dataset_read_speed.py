"""Reading a LeRobot dataset's numeric columns: `lerobot_io.numeric_column` (one Arrow-to-numpy batch) against
`np.asarray(ds.hf_dataset[key])` (row by row through LeRobot's torch transform), on the same opened dataset, in
one run, with the two arrays checked equal.

Every stage that reads states, actions or interaction boxes (policy data, the IDM's labels, the play prompts of
the base video model, annotation) reads whole columns this way.

    python bench/dataset_read_speed.py --dataset /work/quick_outputs/play/3474ddd297e3/dataset \\
        --out docs/results/dataset_read_speed_quick_play.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _bench  # noqa: F401  (puts the checkout on sys.path, offline)
import numpy as np

from dreamfoca.atomic import write_json_atomic
from dreamfoca.data.lerobot_io import numeric_column, open_dataset

COLUMNS = ("observation.state", "action", "observation.roi.agentview", "observation.roi.wrist", "task_index")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="a LeRobot dataset root")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    ds = open_dataset(args.dataset, check_videos=False)
    columns = [k for k in COLUMNS if k in ds.hf_dataset.column_names]
    rows: dict[str, dict] = {}
    for key in columns:
        start = time.perf_counter()
        batch = numeric_column(ds, key)
        batch_s = time.perf_counter() - start
        start = time.perf_counter()
        by_row = np.asarray(ds.hf_dataset[key], dtype=np.float32)
        row_s = time.perf_counter() - start
        if not np.array_equal(batch, by_row):
            raise SystemExit(f"column {key}: numeric_column and the row-by-row read differ")
        rows[key] = {"numeric_column_s": round(batch_s, 4), "row_by_row_s": round(row_s, 3),
                     "speedup": round(row_s / batch_s, 1)}
    total_batch = sum(r["numeric_column_s"] for r in rows.values())
    total_row = sum(r["row_by_row_s"] for r in rows.values())
    result = {"dataset_rows": len(ds.hf_dataset), "episodes": ds.meta.total_episodes, "columns": rows,
              "total_numeric_column_s": round(total_batch, 3), "total_row_by_row_s": round(total_row, 2),
              "speedup": round(total_row / total_batch, 1), "equal": True}
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
