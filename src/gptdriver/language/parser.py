"""Reading a model's answer back: the trajectory, the meta action and the notable objects.

:func:`parse_output` never raises. When no usable trajectory is found, ``trajectory`` is None and
``failure`` holds one of the reason codes below (planners report their shares):

===================  ==========================================================================
``not_text``         the input is not a string
``no_list``          no ``[...]`` list of waypoints
``bad_format``       strict mode only: a readable trajectory, but not in the exact target format
``wrong_count``      the list does not hold 6 points of 2 coordinates each
``not_a_number``     a coordinate is not a number
``non_finite``       a coordinate is NaN or infinite
``absurd_magnitude`` a coordinate is beyond 100 m, which no 3-second plan reaches
===================  ==========================================================================

Strict mode accepts exactly what the targets look like: the answer ends with the list
``[(x1,y1), ..., (x6,y6)]`` (two decimals, no spaces inside points), preceded by a
``Trajectory:`` line when there is anything before it. Tolerant mode (the default) also takes extra
spaces, any number of decimals, a missing ``Trajectory:`` header and text after the list: it reads
the first list after the last ``Trajectory:`` header, or the last list when there is no header.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from gptdriver.frames.types import FUTURE_STEPS
from gptdriver.language.reasoning import TRAJECTORY_HEADER

MAX_ABS_COORDINATE_M = 100.0

FAILURES = ("not_text", "no_list", "bad_format", "wrong_count", "not_a_number", "non_finite", "absurd_magnitude")

_STRICT_NUMBER = r"-?\d+\.\d{2}"
_STRICT_POINT = rf"\({_STRICT_NUMBER},{_STRICT_NUMBER}\)"
_STRICT_LIST = re.compile(rf"\[{_STRICT_POINT}(?:, {_STRICT_POINT}){{{FUTURE_STEPS - 1}}}\]")
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_HEADER = re.compile(r"trajectory\s*:", re.IGNORECASE)
# Patterns avoid nested or adjacent open-ended repeats, so any input is matched in linear time;
# captured lines are stripped in Python.
_META_ACTION = re.compile(r"^[ \t]*meta[ \t]+action[ \t]*:(.*)$", re.IGNORECASE | re.MULTILINE)
_NOTABLE = re.compile(
    r"^[ \t]*(?:-[ \t]*)?notable[ \t]+objects[ \t]+from[ \t]+perception[ \t]*:(.*)$", re.IGNORECASE | re.MULTILINE
)
_POINT = re.compile(r"\(([^()]*)\)")


@dataclass
class ParseResult:
    """trajectory: (6, 2) ego frame, x right, y forward, metres; None on failure (see ``failure``).
    meta_action: the text after ``Meta Action:``; notable_objects: the texts after
    ``Notable Objects from Perception:`` (``None`` entries left out). detail: a readable note on
    the failure."""

    trajectory: np.ndarray | None
    meta_action: str | None = None
    notable_objects: list[str] = field(default_factory=list)
    failure: str | None = None
    detail: str | None = None

    @property
    def ok(self) -> bool:
        return self.trajectory is not None


def parse_output(text: object, strict: bool = False) -> ParseResult:
    """Parse a model's answer (see the module docstring for the formats and failure codes)."""
    if not isinstance(text, str):
        return ParseResult(None, failure="not_text", detail=f"got {type(text).__name__}")
    meta_action, notable = _reasoning_fields(text)
    trajectory, failure, detail = _tolerant_trajectory(text)
    if strict and failure is None and not _is_exact(text):
        trajectory, failure, detail = None, "bad_format", "not the exact '[(x1,y1), ..., (x6,y6)]' target format"
    return ParseResult(trajectory, meta_action, notable, failure, detail)


def _reasoning_fields(text: str) -> tuple[str | None, list[str]]:
    match = _META_ACTION.search(text)
    meta_action = match.group(1).strip() if match else None
    notable = [m.group(1).strip() for m in _NOTABLE.finditer(text)]
    return meta_action or None, [n for n in notable if n and n.lower() != "none"]


def _is_exact(text: str) -> bool:
    before, newline, last_line = text.rpartition("\n")
    if not _STRICT_LIST.fullmatch(last_line):
        return False
    return not newline or before == TRAJECTORY_HEADER or before.endswith("\n" + TRAJECTORY_HEADER)


def _list_body(text: str) -> str | None:
    """The inside of the trajectory's ``[...]``, or None."""
    headers = list(_HEADER.finditer(text))
    if headers:
        region = text[headers[-1].end() :]
        start = region.find("[")
        end = region.find("]", start + 1) if start >= 0 else -1
        return region[start + 1 : end] if end >= 0 else None
    end = text.rfind("]")
    start = text.rfind("[", 0, end) if end >= 0 else -1
    return text[start + 1 : end] if start >= 0 else None


def _tolerant_trajectory(text: str) -> tuple[np.ndarray | None, str | None, str | None]:
    body = _list_body(text)
    if body is None:
        return None, "no_list", "no '[...]' list of waypoints"
    points = [m.group(1).split(",") for m in _POINT.finditer(body)]
    values = []
    for point in points:
        if len(point) != 2:
            return None, "wrong_count", f"a point with {len(point)} coordinates"
        for raw in point:
            word = raw.strip()
            if _NON_FINITE.fullmatch(word):
                return None, "non_finite", f"coordinate {word!r}"
            if not _NUMBER.fullmatch(word):
                return None, "not_a_number", f"coordinate {word[:20]!r}"
            value = float(word)
            if not np.isfinite(value):
                return None, "non_finite", f"coordinate {word[:20]!r} overflows"
            values.append(value)
    if len(points) != FUTURE_STEPS:
        return None, "wrong_count", f"{len(points)} points, expected {FUTURE_STEPS}"
    trajectory = np.array(values, dtype=np.float64).reshape(FUTURE_STEPS, 2)
    if np.any(np.abs(trajectory) > MAX_ABS_COORDINATE_M):
        return None, "absurd_magnitude", f"a coordinate beyond {MAX_ABS_COORDINATE_M:.0f} m"
    return trajectory, None, None
