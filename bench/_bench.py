"""What every bench script shares, imported before anything of the project: the checkout the script sits in on
`sys.path` (the scripts import `dreamfoca` and `stages` from it), Hugging Face offline and MuJoCo headless unless
the caller set them, and the arguments that name a finished outputs tree and the grid point to read."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def tree_parser(doc: str | None, seeds: bool = False) -> argparse.ArgumentParser:
    """A parser titled by the script's docstring's first line, with `--outputs` (a finished outputs tree),
    `--profile`, `--regime` and, with `seeds`, `--seeds` (training seeds counted up from the config's seed)."""
    ap = argparse.ArgumentParser(description=(doc or "").split("\n")[0])
    ap.add_argument("--outputs", type=Path, required=True)
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--regime", type=int, default=10)
    if seeds:
        ap.add_argument("--seeds", type=int, default=1, help="training seeds, from the config's seed up")
    return ap
