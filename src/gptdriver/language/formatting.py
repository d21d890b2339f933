"""How numbers and waypoints are written in prompts and targets: two decimals, no spaces inside a point.

GPT-Driver writes every coordinate with two decimals, so the model predicts metres and centimetres
as separate tokens ("23.17" -> "23" "." "17"). A point is ``(x,y)`` and a list of points is
``[(x1,y1), (x2,y2), ...]``; the parser reads this back (see :mod:`gptdriver.language.parser`).
"""

from __future__ import annotations

import numpy as np

DECIMALS = 2  # GPT-Driver's (one decimal was tried and retired: docs/results.md)
ROUNDING_ERROR_M = 0.5 * 10.0**-DECIMALS  # the worst rounding error of a written coordinate


def number(value: float) -> str:
    """One number with two decimals (Python's rounding, so -0.001 is written ``-0.00``)."""
    return f"{value:.{DECIMALS}f}"


def point(xy) -> str:
    """``(x,y)`` for a (2,) point."""
    return f"({number(xy[0])},{number(xy[1])})"


def point_list(points: np.ndarray) -> str:
    """``[(x1,y1), (x2,y2), ...]`` for (K, 2) points."""
    return "[" + ", ".join(point(p) for p in np.asarray(points, dtype=np.float64)) + "]"
