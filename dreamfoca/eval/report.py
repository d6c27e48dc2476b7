"""The ablation's outputs: results.csv (one row per cell and task), report.md (paper-style tables), bar plots."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from dreamfoca.atomic import write_text_atomic
from dreamfoca.eval.paired import Trials, paired_difference, seeds_needed
from dreamfoca.eval.plots import _save, plt
from dreamfoca.eval.stats import wilson_interval

CSV_FIELDS = ["method", "regime", "seed", "task", "successes", "trials", "success_rate", "ci95_lo", "ci95_hi",
              "evaluate_dir", "policy_dir"]


def write_results_csv(rows: list[dict], path: Path) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    w.writerows({k: r[k] for k in CSV_FIELDS} for r in rows)
    write_text_atomic(path, buf.getvalue())


def cell_means(rows: list[dict]) -> dict[tuple[str, int], dict[int, float]]:
    """(method, regime) -> {seed: mean success over tasks}."""
    out: dict[tuple[str, int], dict[int, list[float]]] = {}
    for r in rows:
        out.setdefault((r["method"], r["regime"]), {}).setdefault(r["seed"], []).append(r["success_rate"])
    return {k: {s: float(np.mean(v)) for s, v in seeds.items()} for k, seeds in out.items()}


def seed_std(values: list[float]) -> float:
    """Sample std over training seeds (ddof = 1); 0 for a single seed."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def pooled_interval(rows: list[dict], method: str, regime: int) -> tuple[float, float]:
    """Wilson 95 % interval of every trial of (method, regime), all seeds and tasks pooled."""
    mine = [r for r in rows if r["method"] == method and r["regime"] == regime]
    return wilson_interval(sum(r["successes"] for r in mine), sum(r["trials"] for r in mine))


def render_report(rows: list[dict], methods: list[str], labels: dict[str, str], regimes: list[int],
                  cells: list[dict], trials: dict[tuple[str, int], Trials] | None = None,
                  pairs: list[tuple[str, str]] = (), title: str = "# dreamfoca ablation") -> str:
    """`trials` ((method, regime) -> per-trial successes) and `pairs` ((a, b): a against b) add the paired
    differences; pairs naming a method the grid lacks are left out."""
    means = cell_means(rows)
    lines = [title, "",
             "Closed-loop success on held-out initial states (disjoint from every demo and play seed). Each number is "
             "the mean over tasks of per-task success; ± is the sample std over training seeds (ddof = 1, every "
             "seed listed); the Wilson 95% interval pools all trials of a cell.", "",
             "## Headline (mean success over tasks)", "",
             "| method | " + " | ".join(f"regime {g}%" for g in regimes) + " |",
             "|---|" + "---|" * len(regimes)]
    for m in methods:
        cols = []
        for g in regimes:
            seeds = means.get((m, g), {})
            if not seeds:
                cols.append("–")
                continue
            vals = list(seeds.values())
            lo, hi = pooled_interval(rows, m, g)
            listed = ", ".join(f"s{s}: {v:.3f}" for s, v in sorted(seeds.items()))
            spread = f" ± {seed_std(vals):.3f}" if len(vals) > 1 else ""  # no spread from one seed
            cols.append(f"{np.mean(vals):.3f}{spread} [{lo:.2f}, {hi:.2f}] ({listed})")
        lines.append(f"| {labels[m]} | " + " | ".join(cols) + " |")
    if trials:
        lines += paired_section(trials, [(a, b) for a, b in pairs if a in methods and b in methods], labels, regimes)
    for g in regimes:
        tasks = sorted({r["task"] for r in rows if r["regime"] == g})
        lines += ["", f"## Per task, regime {g}% (success rate, mean over seeds)", "",
                  "| task | " + " | ".join(labels[m] for m in methods) + " |", "|---|" + "---|" * len(methods)]
        for t in tasks:
            vals = []
            for m in methods:
                rs = [r["success_rate"] for r in rows if r["method"] == m and r["regime"] == g and r["task"] == t]
                vals.append(f"{np.mean(rs):.2f}" if rs else "–")
            lines.append(f"| {t} | " + " | ".join(vals) + " |")
    lines += ["", "## Cells (configs and hashes behind each number)", "",
              "| method | regime | seed | overrides | evaluate dir | policy dir | trials | successes |",
              "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        ov = " ".join(f"{k}={'null' if v is None else v}" for k, v in c["overrides"].items())
        lines.append(f"| {labels[c['method']]} | {c['regime']} | {c['seed']} | `{ov}` | `{c['evaluate_dir']}` | "
                     f"`{c['policy_dir']}` | {c['trials']} | {c['successes']} |")
    lines += compute_section(cells, labels)
    return "\n".join(lines) + "\n"


def paired_section(trials: dict[tuple[str, int], Trials], pairs: list[tuple[str, str]], labels: dict[str, str],
                   regimes: list[int], effect: float = 0.03) -> list[str]:
    """The paired-difference table (see `dreamfoca.eval.paired`) and how many seeds would separate `effect`."""
    lines = ["", "## Paired differences (the same trials: training seed x task x initial state)", "",
             "Difference in mean success, A − B, in points; 95 % interval from a stratified bootstrap (10 000 "
             "resamples of the trials inside each training seed x task stratum, the same trials for both); "
             f"verdict at 95 %. The last column is the training seeds a two-sided 95 % test would need to detect "
             f"a {100 * effect:.0f}-point difference with 80 % power, from the measured within-trial and "
             "seed-to-seed variances, at this grid's trials per task and at 50 per task (LIBERO's standard).", "",
             "| A | B | regime | A − B (pts) | 95 % interval | per seed | verdict | paired trials | "
             f"seeds for {100 * effect:.0f} pts (now / 50 per task) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g in regimes:
        for a, b in pairs:
            if (a, g) not in trials or (b, g) not in trials:
                continue
            p = paired_difference(trials[(a, g)], trials[(b, g)])
            need = [seeds_needed(p, effect, n, p.tasks) for n in (p.trials_per_task, 50)]
            need_s = " / ".join("–" if n is None else str(n) for n in need)
            per_seed = ", ".join(f"s{s}: {100 * v:+.1f}" for s, v in p.per_seed.items())
            lines.append(f"| {labels[a]} | {labels[b]} | {g} | {100 * p.diff:+.1f} | [{100 * p.lo:+.1f}, "
                         f"{100 * p.hi:+.1f}] | {per_seed} | {p.verdict} | {p.trials} | {need_s} |")
    return lines


def compute_section(cells: list[dict], labels: dict[str, str]) -> list[str]:
    """What the grid costs, from each stage's build seconds (every attempt): a stage used by one cell counts for
    that cell; one used by several (play, V, demos, the video model, ...) is listed once as shared. The total
    over distinct stage dirs is the grid's cost from nothing; cached stages count with the wall time they took
    when built."""
    users: dict[str, int] = {}
    for c in cells:
        for st in c["stages"]:
            users[st["dir"]] = users.get(st["dir"], 0) + 1
    lines = ["", "## Compute (wall seconds of each stage's build, every attempt of a resumed one included)", "",
             "| method | regime | seed | own stages | seconds |", "|---|---|---|---|---|"]
    own_total, per_seed = 0.0, {}
    for c in cells:
        own = [st for st in c["stages"] if users[st["dir"]] == 1]
        sec = sum(st["seconds"] for st in own)
        own_total += sec
        per_seed[c["seed"]] = per_seed.get(c["seed"], 0.0) + sec
        desc = ", ".join(f"{st['stage']} {st['seconds']:.0f}" for st in own)
        lines.append(f"| {labels[c['method']]} | {c['regime']} | {c['seed']} | {desc} | {sec:.0f} |")
    shared = {st["dir"]: st for c in cells for st in c["stages"] if users[st["dir"]] > 1}
    shared_total = sum(st["seconds"] for st in shared.values())
    lines += ["", "| shared stage | dir | seconds |", "|---|---|---|"]
    lines += [f"| {st['stage']} | `{d}` | {st['seconds']:.0f} |" for d, st in shared.items()]
    seeds = ", ".join(f"seed {s}: {v / 60:.1f} min" for s, v in sorted(per_seed.items()))
    lines += ["", f"Cells' own stages: {own_total / 60:.1f} min ({seeds}); shared stages: {shared_total / 60:.1f} "
              f"min; total from nothing: {(own_total + shared_total) / 60:.1f} min."]
    return lines


def bar_plots(rows: list[dict], methods: list[str], labels: dict[str, str], regimes: list[int], out: Path) -> None:
    means = cell_means(rows)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        mu = [np.mean(list(means.get((m, g), {0: np.nan}).values())) for g in regimes]
        sd = [seed_std(list(means.get((m, g), {0: np.nan}).values())) for g in regimes]
        ax.bar(np.arange(len(regimes)) + j * width, mu, width, yerr=sd, capsize=3, label=labels[m])
    ax.set_xticks(np.arange(len(regimes)) + 0.4 - width / 2, [f"{g}% demos" for g in regimes])
    ax.set_ylabel("mean success")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    ax.set_title("closed-loop success (± std over seeds)")
    _save(fig, out / "success_by_method.png")
    for g in regimes:
        tasks = sorted({r["task"] for r in rows if r["regime"] == g})
        fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(tasks)), 4))
        for j, m in enumerate(methods):
            vals = [np.mean([r["success_rate"] for r in rows if r["method"] == m and r["regime"] == g
                             and r["task"] == t] or [np.nan]) for t in tasks]
            ax.bar(np.arange(len(tasks)) + j * width, vals, width, label=labels[m])
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks, rotation=55, ha="right", fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate")
        ax.legend(fontsize=7)
        ax.set_title(f"per task, regime {g}%")
        _save(fig, out / f"per_task_regime{g}.png")


def regime_curve(rows: list[dict], methods: list[str], labels: dict[str, str], demos_per_task: dict[int, int],
                 out: Path) -> None:
    """Success against the number of demos per task (the paper's stress test): per method, the mean over seeds
    of the mean over tasks, with the Wilson 95 % interval of the pooled trials, at each regime."""
    regimes = sorted(demos_per_task)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for m in methods:
        means = cell_means([r for r in rows if r["method"] == m])
        mu, lo, hi = [], [], []
        for g in regimes:
            mu.append(np.mean(list(means.get((m, g), {0: np.nan}).values())))
            a, b = pooled_interval(rows, m, g) if means.get((m, g)) else (np.nan, np.nan)
            lo.append(mu[-1] - a)
            hi.append(b - mu[-1])
        x = [demos_per_task[g] for g in regimes]
        ax.errorbar(x, mu, yerr=[np.clip(lo, 0, None), np.clip(hi, 0, None)], marker="o", capsize=3, label=labels[m])
    ax.set_xscale("log")
    ax.set_xticks([demos_per_task[g] for g in regimes],
                  [f"{demos_per_task[g]}\n({g} %)" for g in regimes])
    ax.minorticks_off()
    ax.set_xlabel("demos per task (regime)")
    ax.set_ylabel("mean success over tasks")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    ax.set_title("success vs demos (Wilson 95 % of the pooled trials)")
    _save(fig, out / "success_vs_demos.png")
