"""The demo's PNG plots (matplotlib, Agg): per-joint-class figures with and without feedback, error over time."""
import os
from typing import Dict, List

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)
import numpy as np  # noqa: E402

from .demo_report import CLASSES  # noqa: E402

RUNS = (("no_feedback", "w/o feedback", "#999999"), ("feedback", "with feedback", "#1f77b4"))


def _value(figures: Dict[str, float], key: str, scale: float) -> float:
    value = figures.get(key)
    return np.nan if value is None else scale * value


def per_joint(runs: Dict[str, dict], path: str) -> str:
    """Grouped bars of 2D JDR (%) and 3D MPJPE (mm) per joint class, one bar per run."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), dpi=80)
    x = np.arange(len(CLASSES))
    for ax, (key, scale, label) in zip(axes, (("jdr_2d", 100.0, "2D JDR (%)"), ("mpjpe_mm", 1.0, "3D MPJPE (mm)"))):
        for i, (run, name, colour) in enumerate(RUNS):
            values = [_value(runs[run][key], c, scale) for c in CLASSES]
            ax.bar(x + (i - 0.5) * 0.38, values, 0.38, label=name, color=colour)
        ax.set_xticks(x)
        ax.set_xticklabels(CLASSES, rotation=30)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(50, 100)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _smooth(values: List[float], window: int) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if len(values) < window:
        return values
    kernel = np.ones(window)
    return np.convolve(values, kernel, mode="same") / np.convolve(np.ones(len(values)), kernel, mode="same")


def over_time(runs: Dict[str, dict], path: str, window: int = 5) -> str:
    """Mean joint error of each published frame over scene time (moving average over `window` frames)."""
    fig, ax = plt.subplots(figsize=(10, 3.0), dpi=80)
    for run, name, colour in RUNS:
        series = runs[run]["error_over_time"]
        ax.plot(series["t_s"], _smooth(series["mpjpe_mm"], window), label=name, color=colour, lw=1.2)
    ax.set_xlabel("scene time (s)")
    ax.set_ylabel("MPJPE (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_plots(runs: Dict[str, dict], out_dir: str) -> List[str]:
    """Both plots into `out_dir`; returns their paths."""
    return [per_joint(runs, os.path.join(out_dir, "per_joint.png")),
            over_time(runs, os.path.join(out_dir, "error_over_time.png"))]
