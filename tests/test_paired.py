"""Paired differences between methods evaluated on the same trials: estimate, stratified bootstrap, power."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dreamfoca.eval.paired import paired_difference, seeds_needed
from dreamfoca.eval.report import render_report, seed_std


def _trials(success: dict[tuple[int, str], list[int]]) -> dict[tuple[int, str, int], int]:
    return {(s, t, 1_000_000 + i): v for (s, t), vs in success.items() for i, v in enumerate(vs)}


def test_estimate_and_per_seed_values_by_hand():
    a = _trials({(0, "x"): [1, 1, 1, 0], (0, "y"): [1, 0, 0, 0], (1, "x"): [1, 1, 0, 0], (1, "y"): [0, 0, 0, 0]})
    b = _trials({(0, "x"): [1, 0, 0, 0], (0, "y"): [1, 0, 0, 0], (1, "x"): [0, 0, 0, 0], (1, "y"): [0, 0, 0, 1]})
    p = paired_difference(a, b)
    # seed 0: x +2/4, y 0 -> +0.25; seed 1: x +2/4, y -1/4 -> +0.125
    assert p.per_seed == {0: 0.25, 1: 0.125} and p.diff == pytest.approx(0.1875) and p.trials == 16
    assert p.between_var == pytest.approx(np.var([0.25, 0.125], ddof=1))
    # within-stratum sample variances of the differences: x0 [0,1,1,0] 1/3, y0 0, x1 [1,1,0,0] 1/3, y1 [0,0,0,-1] 1/4
    assert p.within_var == pytest.approx((1 / 3 + 0 + 1 / 3 + 1 / 4) / 4)
    assert p.lo <= p.diff <= p.hi


def test_identical_methods_are_not_separated_and_clear_gains_are():
    rng = np.random.default_rng(1)
    base = _trials({(s, t): list(rng.integers(0, 2, 20)) for s in range(3) for t in "abcde"})
    same = paired_difference(base, dict(base))
    assert same.diff == 0 and same.lo == 0 and same.hi == 0 and same.verdict == "not separated"
    better = {k: 1 for k in base}  # succeeds everywhere
    p = paired_difference(better, base)
    assert p.verdict == "better" and p.lo > 0.3
    assert paired_difference(base, better).verdict == "worse"
    with pytest.raises(ValueError, match="share no trials"):
        paired_difference(base, {(9, "z", 1): 1})


def test_one_stratum_matches_scipys_percentile_bootstrap():
    """With a single (seed, task) stratum the stratified bootstrap is the plain one: compare with SciPy."""
    from scipy.stats import bootstrap

    rng = np.random.default_rng(3)
    a_vals, b_vals = rng.integers(0, 2, 200), rng.integers(0, 2, 200) * rng.integers(0, 2, 200)
    p = paired_difference(_trials({(0, "t"): list(a_vals)}), _trials({(0, "t"): list(b_vals)}), resamples=20_000)
    ref = bootstrap(((a_vals - b_vals).astype(float),), np.mean, n_resamples=20_000, method="percentile",
                    random_state=0).confidence_interval
    assert p.lo == pytest.approx(ref.low, abs=0.01) and p.hi == pytest.approx(ref.high, abs=0.01)


def test_seeds_needed_from_the_variance_components():
    a = _trials({(s, "t"): [1] * (10 + s) + [0] * (10 - s) for s in range(3)})
    b = _trials({(s, "t"): [0] * 20 for s in range(3)})
    p = paired_difference(a, b)
    seed_part = max(0.0, p.between_var - p.within_var / 20)
    expected = math.ceil((seed_part + p.within_var / (1 * 50)) * ((1.959964 + 0.841621) / 0.03) ** 2)
    assert seeds_needed(p, 0.03, 50, 1) == max(2, expected)
    one_seed = paired_difference(_trials({(0, "t"): [1, 0]}), _trials({(0, "t"): [0, 0]}))
    assert seeds_needed(one_seed, 0.03, 50, 1) is None


def test_report_has_the_paired_table_and_sample_std():
    rng = np.random.default_rng(0)
    trials, rows = {}, []
    for m, p_success in (("baseline", 0.3), ("foca_imp", 0.6)):
        t = _trials({(s, task): list((rng.random(20) < p_success).astype(int)) for s in range(3) for task in "ab"})
        trials[(m, 10)] = t
        for s in range(3):
            for task in "ab":
                k = sum(v for (ss, tt, _), v in t.items() if ss == s and tt == task)
                rows.append({"method": m, "regime": 10, "seed": s, "task": task, "successes": k, "trials": 20,
                             "success_rate": k / 20})
    labels = {"baseline": "baseline", "foca_imp": "FOCA(Imp)"}
    text = render_report(rows, ["baseline", "foca_imp"], labels, [10], [], trials,
                         [("foca_imp", "baseline"), ("foca_dg", "baseline")])
    assert "## Paired differences" in text and "foca_dg" not in text
    (line,) = [ln for ln in text.splitlines() if ln.startswith("| FOCA(Imp) | baseline | 10 |")]
    p = paired_difference(trials[("foca_imp", 10)], trials[("baseline", 10)])
    assert f"{100 * p.diff:+.1f}" in line and p.verdict in line and "| 120 |" in line
    seeds = [np.mean([r["success_rate"] for r in rows if r["method"] == "foca_imp" and r["seed"] == s])
             for s in range(3)]
    assert f"± {seed_std(seeds):.3f}" in text and seed_std(seeds) == pytest.approx(np.std(seeds, ddof=1))
    one = render_report([r for r in rows if r["seed"] == 0], ["foca_imp"], labels, [10], [])
    (row,) = [ln for ln in one.splitlines() if ln.startswith("| FOCA(Imp) |")]
    assert "±" not in row and f"(s0: {seeds[0]:.3f})" in row  # one seed has no spread to show
