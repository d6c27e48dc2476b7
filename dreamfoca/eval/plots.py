"""Plots people look at: loss curves, metric-vs-horizon lines (PNG, written atomically)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dreamfoca.atomic import atomic_path


def _save(fig, path: Path) -> None:
    with atomic_path(path, keep_suffix=True) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def loss_curves(curves: dict[str, list[float]], path: Path, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, values in curves.items():
        v = np.asarray(values, dtype=float)
        window = max(1, len(v) // 50)
        smooth = np.convolve(v, np.ones(window) / window, mode="valid") if len(v) >= window else v
        ax.plot(np.arange(len(smooth)) + window - 1, smooth, label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    _save(fig, path)


def metric_lines(series: dict[str, list[float]], x: list[float], path: Path, ylabel: str, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, values in series.items():
        ax.plot(x, values, marker="o", label=name)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    _save(fig, path)


def success_bars(per_task: dict[str, dict], path: Path, title: str = "") -> None:
    """Per-task success rate with its Wilson 95% interval as error bars."""
    names = list(per_task)
    rates = np.array([per_task[n]["success_rate"] for n in names])
    lo = np.array([per_task[n]["ci95"][0] for n in names])
    hi = np.array([per_task[n]["ci95"][1] for n in names])
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(names)), 3.8))
    ax.bar(range(len(names)), rates, yerr=[rates - lo, hi - rates], capsize=3, color="#4c72b0")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(title, fontsize=8)
    _save(fig, path)
