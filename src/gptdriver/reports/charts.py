"""PNG charts of evaluation results: one group of bars per horizon, one bar per planner.

Drawn on matplotlib's Agg canvas directly (no pyplot, no display), so they work headless and
leave matplotlib's global backend alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gptdriver.evaluation.evaluate import EvaluationResult
from gptdriver.evaluation.metrics import HORIZON_KEYS

_LABELS = {"l2": "L2 error (m)", "collision": "collision rate (%)"}


def horizon_chart(
    results: Mapping[str, EvaluationResult], metric: str, path: str | Path, title: str | None = None
) -> Path:
    """Bar chart of ``metric`` (``l2`` or ``collision``) at 1 s, 2 s, 3 s and avg for each planner."""
    if metric not in _LABELS:
        raise ValueError(f"metric must be one of {sorted(_LABELS)}, got {metric!r}")
    path = Path(path)
    names = list(results)
    figure = Figure(figsize=(max(6.0, 1.2 + 0.9 * len(names) * len(HORIZON_KEYS) / 2), 4.0), dpi=120)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    positions = np.arange(len(HORIZON_KEYS))
    width = 0.8 / max(len(names), 1)
    for index, name in enumerate(names):
        values = [getattr(results[name], metric)[key] for key in HORIZON_KEYS]
        heights = [np.nan if v is None else v for v in values]
        bars = axes.bar(positions + (index - (len(names) - 1) / 2) * width, heights, width, label=name)
        axes.bar_label(bars, labels=["-" if v is None else f"{v:.2f}" for v in values], fontsize=7, padding=1)
    axes.set_xticks(positions, HORIZON_KEYS)
    axes.set_xlabel("horizon")
    axes.set_ylabel(_LABELS[metric])
    conventions = sorted({r.convention.value for r in results.values()})
    axes.set_title(title or f"{_LABELS[metric]} ({', '.join(conventions)} convention)")
    axes.legend(fontsize=8)
    axes.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
