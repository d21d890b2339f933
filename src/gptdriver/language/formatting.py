"""How numbers and waypoints are written in prompts and targets: two decimals, no spaces inside a point.

GPT-Driver writes every coordinate with two decimals, so the model predicts metres and centimetres
as separate tokens ("23.17" -> "23" "." "17"). A point is ``(x,y)`` and a list of points is
``[(x1,y1), (x2,y2), ...]``; the parser reads this back (see :mod:`gptdriver.language.parser`).

One decimal (``PromptConfig.decimals``, not in the paper) writes decimetres instead, at a rounding
error of 5 cm. With a digit-level tokenizer that is a token fewer per number; with the paper's
split ("23" "." "4") it is as many tokens, with ten choices for the decimal instead of a hundred.
"""

from __future__ import annotations

import numpy as np

DECIMALS = 2  # GPT-Driver's
DECIMAL_CHOICES = (1, 2)


def rounding_error_m(decimals: int = DECIMALS) -> float:
    """The worst rounding error of a written coordinate, in metres."""
    return 0.5 * 10.0**-decimals


def number(value: float, decimals: int = DECIMALS) -> str:
    """One number with ``decimals`` decimals (Python's rounding, so -0.001 is written ``-0.00``)."""
    return f"{value:.{decimals}f}"


def point(xy, decimals: int = DECIMALS) -> str:
    """``(x,y)`` for a (2,) point."""
    return f"({number(xy[0], decimals)},{number(xy[1], decimals)})"


def point_list(points: np.ndarray, decimals: int = DECIMALS) -> str:
    """``[(x1,y1), (x2,y2), ...]`` for (K, 2) points."""
    return "[" + ", ".join(point(p, decimals) for p in np.asarray(points, dtype=np.float64)) + "]"
