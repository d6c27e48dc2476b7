"""Nested demo-budget regimes: per task, a fixed permutation of its episodes; regime p% takes a prefix.

Prefixes of one permutation make the subsets nested (10% is inside 40% is inside 100%), so a method's
gain from more data is never confounded with a different draw of demos.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np


def regime_size(percent: int, episodes: int) -> int:
    """Demos of a task in a regime: `percent` % of its `episodes`, rounded up, at least one."""
    return max(1, math.ceil(percent / 100 * episodes - 1e-9))


def regime_subsets(episodes_by_task: dict[str, list[int]], regimes: list[int], seed: int) -> dict[str, list[int]]:
    """regime (as str) -> sorted dataset episode indices; at least one episode per task."""
    out: dict[str, list[int]] = {str(r): [] for r in regimes}
    for task, indices in episodes_by_task.items():
        task_seed = int(hashlib.sha256(f"{seed}:{task}".encode()).hexdigest()[:8], 16)
        order = np.random.default_rng(task_seed).permutation(len(indices))
        for r in regimes:
            out[str(r)] += [indices[i] for i in order[:regime_size(r, len(indices))]]
    return {r: sorted(v) for r, v in out.items()}


def extra_starts(tasks: dict[int, str], regime: list[int], per_task: int) -> dict[int, int]:
    """`per_task` further episodes of each regime task from outside the regime (lowest indices first) -> the
    regime demo of the same task they borrow their described motion and length from (round robin). A synthesis
    plan reads only their first frame, its setting and initial state: a scene photographed, never demonstrated.
    `tasks`: episode index -> task name, over the whole demo superset."""
    if per_task <= 0:
        return {}
    chosen: set[int] = set(regime)
    templates: dict[str, list[int]] = {}
    for ep in regime:
        templates.setdefault(tasks[ep], []).append(ep)
    out: dict[int, int] = {}
    for task, own in templates.items():
        spare = sorted(ep for ep, t in tasks.items() if t == task and ep not in chosen)
        if len(spare) < per_task:
            raise ValueError(f"synth.extra_starts={per_task}, but {task} has only {len(spare)} demos outside the "
                             f"regime; lower synth.extra_starts or raise demos.episodes_per_task")
        out.update({ep: own[i % len(own)] for i, ep in enumerate(spare[:per_task])})
    return out
