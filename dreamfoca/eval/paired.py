"""Paired comparisons of two methods evaluated on the same trials (training seed, task, initial state).

Every method of an ablation runs the identical held-out initial states per training seed, so the per-trial
difference in success removes the trial-to-trial variation both methods share. The estimate is the mean over
strata (training seed x task) of the mean per-trial difference, i.e. the difference in mean success over tasks,
averaged over seeds; its 95 % interval comes from a stratified bootstrap that resamples trials with replacement
inside each (seed, task) stratum, the same trials for both methods. The verdict is "better" / "worse" when the
interval excludes 0, else "not separated".
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Trials = dict[tuple[int, str, int], int]  # (training seed, task, initial-state seed) -> success 0/1


def read_trials(evaluate_dir: Path | str) -> dict[tuple[str, int], int]:
    """An evaluation's `trials.csv` as (task, initial-state seed) -> success."""
    with open(Path(evaluate_dir) / "trials.csv", newline="") as f:
        return {(r["task"], int(r["seed"])): int(r["success"]) for r in csv.DictReader(f)}


@dataclass(frozen=True)
class Paired:
    diff: float                  # mean paired difference in success (a - b), in [-1, 1]
    lo: float                    # 95 % stratified-bootstrap interval
    hi: float
    per_seed: dict[int, float]   # the difference in mean success over tasks, per training seed
    trials: int                  # paired trials
    tasks: int                   # tasks the trials cover
    within_var: float            # mean within-stratum variance of the per-trial difference
    between_var: float           # sample variance (ddof = 1) of the per-seed differences; nan for one seed

    @property
    def trials_per_task(self) -> int:
        """Paired trials per task and training seed."""
        return self.trials // max(1, self.tasks * len(self.per_seed))

    @property
    def verdict(self) -> str:
        return "better" if self.lo > 0 else "worse" if self.hi < 0 else "not separated"


def paired_difference(a: Trials, b: Trials, resamples: int = 10_000, seed: int = 0) -> Paired:
    """`a` minus `b` over the trials both have; a ValueError when they share none."""
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("the two methods share no trials; compare cells evaluated on the same seeds")
    strata: dict[tuple[int, str], list[int]] = {}
    for k in keys:
        strata.setdefault(k[:2], []).append(a[k] - b[k])
    diffs = [np.asarray(v, dtype=np.float64) for v in strata.values()]
    rng = np.random.default_rng(seed)
    boot = np.mean([d[rng.integers(0, len(d), size=(resamples, len(d)))].mean(axis=1) for d in diffs], axis=0)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    by_seed: dict[int, list[float]] = {}
    for (s, _), d in zip(strata, diffs, strict=True):
        by_seed.setdefault(s, []).append(float(d.mean()))
    per_seed = {s: float(np.mean(v)) for s, v in sorted(by_seed.items())}
    within = float(np.mean([d.var(ddof=1) if len(d) > 1 else 0.0 for d in diffs]))
    between = float(np.var(list(per_seed.values()), ddof=1)) if len(per_seed) > 1 else float("nan")
    return Paired(diff=float(np.mean([d.mean() for d in diffs])), lo=float(lo), hi=float(hi), per_seed=per_seed,
                  trials=len(keys), tasks=len({task for _, task in strata}), within_var=within, between_var=between)


def seeds_needed(p: Paired, effect: float, trials_per_task: int, tasks: int, z_alpha: float = 1.959964,
                 z_power: float = 0.841621) -> int | None:
    """Training seeds for a two-sided 95 % test to detect `effect` with 80 % power, `trials_per_task` trials per
    task and seed, from the measured variances: Var(estimate) = sigma_b^2 / S + sigma_w^2 / (S * tasks * trials)
    with sigma_b^2 the seed-to-seed part (per-seed variance less its trial noise, floored at 0). None when the
    seed-to-seed variance was not measured (one seed)."""
    if math.isnan(p.between_var):
        return None
    n_now = p.trials / len(p.per_seed)  # paired trials per seed
    seed_part = max(0.0, p.between_var - p.within_var / n_now)
    per_seed_var = seed_part + p.within_var / (tasks * trials_per_task)
    return max(2, math.ceil(per_seed_var * ((z_alpha + z_power) / effect) ** 2))
