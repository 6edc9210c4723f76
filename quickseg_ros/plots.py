"""Figures people look at (training curves), written as PNG with matplotlib's Agg backend."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # no display on a robot computer or in CI
import matplotlib.pyplot as plt  # noqa: E402


def save_curves(path: Path, series: dict[str, tuple[Sequence[float], Sequence[float]]], xlabel: str, ylabel: str,
                title: str, smooth: int = 1) -> Path:
    """One line per series (name -> (xs, ys)); ``smooth`` > 1 adds a running mean."""
    figure, axes = plt.subplots(figsize=(7, 4), dpi=110)
    for name, (xs, ys) in series.items():
        xs, ys = list(xs), list(ys)
        if smooth > 1 and len(ys) >= smooth:
            axes.plot(xs, ys, alpha=0.25, linewidth=0.8)
            mean = [sum(ys[max(0, i - smooth + 1):i + 1]) / len(ys[max(0, i - smooth + 1):i + 1])
                    for i in range(len(ys))]
            axes.plot(xs, mean, label=f"{name} (running mean of {smooth})", linewidth=1.6)
        else:
            axes.plot(xs, ys, marker="o" if len(xs) < 20 else None, label=name)
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    return _save(figure, path)


def save_panels(path: Path, panels: list[tuple[str, Sequence[float], Sequence[float]]], xlabel: str,
                title: str) -> Path:
    """Panels stacked over one shared x axis: (y label, xs, ys) each, e.g. loss and mIoU
    against time."""
    figure, axes = plt.subplots(len(panels), 1, figsize=(7, 2.6 * len(panels)), dpi=110, sharex=True,
                                squeeze=False)
    for ax, (ylabel, xs, ys) in zip(axes[:, 0], panels):
        ax.plot(list(xs), list(ys), marker="o" if len(xs) < 20 else None)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(xlabel)
    axes[0, 0].set_title(title)
    return _save(figure, path)


def _save(figure, path: Path) -> Path:
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path


def save_bars(path: Path, names: Sequence[str], values: Sequence[float], xlabel: str, title: str) -> Path:
    """One horizontal bar per name (a score per item), the first at the bottom, its value beside it."""
    figure, axes = plt.subplots(figsize=(7, 0.8 + 0.32 * max(1, len(names))), dpi=110)
    positions = range(len(names))
    axes.barh(list(positions), list(values), color="#3b7dd8")
    for position, value in zip(positions, values):
        axes.text(value + 0.5, position, f"{value:.1f}", va="center", fontsize=8)
    axes.set_yticks(list(positions), list(names), fontsize=8)
    axes.set_xlim(0, 105)
    axes.set_xlabel(xlabel)
    axes.set_title(title)
    axes.grid(axis="x", alpha=0.3)
    return _save(figure, path)
