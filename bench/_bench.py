"""What every bench script shares, imported before anything of the project: the checkout the script sits in on
`sys.path` (the scripts import `dreamfoca` and `stages` from it), Hugging Face offline and MuJoCo headless unless
the caller set them, the arguments that name a finished outputs tree and the grid point to read, and the config
those arguments and the script's `key=value` overrides give."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
# the expert's fresh style seed for a held-out episode: its seed + this (another run of the expert; + 1000 d for
# the d-th of several)
ORACLE_STYLE_OFFSET = 7_000_000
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


def bench_config(overrides: list[str], **given: Any) -> tuple[Any, dict[str, str]]:
    """(the config, the override pairs) of `given` (the parser's --profile, --regime, ...; None: left out) then the
    script's `key=value` arguments, parsed and checked as runner.py does: a malformed argument, a key given twice
    or an unknown key exits with a one-line error."""
    from dreamfoca.pipeline.config import ConfigError, load_config, parse_cli

    for arg in overrides:
        key = arg.split("=", 1)[0].strip()
        if key in given:
            raise SystemExit(f"error: {key} is this script's --{key} option; drop {arg} and pass --{key} instead")
    try:
        pairs = parse_cli([f"{k}={v}" for k, v in given.items() if v is not None] + list(overrides))
        cfg, _ = load_config(dict(pairs))  # load_config takes the control keys (profile, ...) out of its dict
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    return cfg, pairs


def episode_trials(ids: list, shares: list[float | None]) -> dict[tuple[int, str, int], float]:
    """Per-episode shares of (task, seed) episodes as `eval.paired` trials, one stratum per task, leaving out
    the episodes without a value."""
    return {(0, task, int(seed)): v for (task, seed), v in zip(ids, shares, strict=True) if v is not None}


def paired_episodes(a: dict, b: dict) -> dict:
    """`eval.paired.paired_difference` of two `episode_trials` (a - b) as a result file records it."""
    from dreamfoca.eval.paired import paired_difference

    p = paired_difference(a, b)
    return {"diff": round(p.diff, 4), "ci95": [round(p.lo, 4), round(p.hi, 4)], "verdict": p.verdict,
            "episodes": p.trials, "tasks": p.tasks}
