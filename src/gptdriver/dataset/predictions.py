"""Prediction files: one planner's answers for a split, as JSON lines or GPT-Driver's pickle.

JSON lines (``.jsonl``), one record per frame token::

    {"token": "...", "trajectory": [[x, y], ... 6 rows] | null, "failure": "why" | null,
     "text": ..., "meta_action": ..., "notable_objects": [...],
     "prompt_tokens": ..., "completion_tokens": ..., "latency_s": ...,
     "reflection": {"object_index": i, "category": "car", "position": [x, y], "time_s": 1.5,
                    "replaced_by": "braking 4 m/s^2" | null, "first_answer": ..., "contact_s": 2.1}}

Trajectories are in the ego frame (x right, y forward, metres) at 0.5 s .. 3 s. The fields after
``failure`` are optional (``reflection`` only where self-reflection found the answer colliding with a
predicted object; see :class:`~gptdriver.frames.plan.Reflection`). A failed frame keeps its record
with ``"trajectory": null`` and the reason, so evaluation counts it instead of losing it.

Writers append one line at a time and flush, so a killed writer leaves at most one torn final line.
Reading reports such a line (a :class:`TornLineWarning`) and ignores it; appending first cuts it off,
so a resumed run re-plans that frame. Any other malformed line is an error naming file and line.

GPT-Driver's own output is a pickle of ``{token: np.array((6, 2))}``; see
:func:`read_gptdriver_pickle` and :func:`write_gptdriver_pickle`.
"""

from __future__ import annotations

import json
import os
import pickle
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gptdriver.errors import GptDriverError, GptDriverWarning
from gptdriver.frames.plan import Plan, Reflection
from gptdriver.frames.types import FUTURE_STEPS
from gptdriver.io import load_pickle, write_bytes_atomically
from gptdriver.safejson import COORDINATE_BOUND_M, Coordinate, FiniteNumber, JsonLimits, parse, read_bytes, validated

# One record is a few kilobytes; a line of megabytes is not a prediction.
LINE_LIMITS = JsonLimits(max_bytes=4 << 20, max_depth=8)


class PredictionFileError(GptDriverError):
    """A predictions file is missing, malformed or holds a token twice."""


class TornLineWarning(GptDriverWarning):
    """The last line of a predictions file is incomplete: its writer was interrupted."""


def trajectory_problem(trajectory) -> str | None:
    """Why ``trajectory`` is not a (6, 2) array of finite numbers within the coordinate bound, or
    None when it is. Booleans are not numbers here."""
    try:
        array = np.asarray(trajectory)
        if array.dtype.kind not in "iuf":
            raise TypeError(array.dtype)
        array = array.astype(np.float64)
    except (TypeError, ValueError, OverflowError):
        return "trajectory is not numeric"
    if array.shape != (FUTURE_STEPS, 2):
        return f"trajectory has shape {array.shape}, expected ({FUTURE_STEPS}, 2)"
    if not np.all(np.isfinite(array)):
        return "trajectory contains NaN or inf"
    if np.abs(array).max() > COORDINATE_BOUND_M:
        return f"trajectory has coordinates beyond {COORDINATE_BOUND_M:g} m of the ego"
    return None


def plan_to_record(plan: Plan) -> dict:
    """The JSON record of a plan. Raises :class:`PredictionFileError` for a plan that breaks the format."""
    if not isinstance(plan.token, str) or not plan.token:
        raise PredictionFileError(f"plan token must be a non-empty string, got {plan.token!r}")
    trajectory = None
    if plan.trajectory is not None:
        problem = trajectory_problem(plan.trajectory)
        if problem:
            raise PredictionFileError(f"plan for frame {plan.token!r}: {problem}; store a failure instead")
        trajectory = np.asarray(plan.trajectory, dtype=np.float64).tolist()
    record = {"token": plan.token, "trajectory": trajectory, "failure": plan.failure}
    optional = {
        "text": plan.text,
        "meta_action": plan.meta_action,
        "notable_objects": list(plan.notable_objects) or None,
        "prompt_tokens": plan.prompt_tokens,
        "completion_tokens": plan.completion_tokens,
        "latency_s": plan.latency_s,
        "reflection": None if plan.reflection is None else reflection_record(plan.reflection),
    }
    record.update({key: value for key, value in optional.items() if value is not None})
    return record


def reflection_record(reflection: Reflection) -> dict:
    """The JSON form of a plan's self-reflection (the predictions file's and the server's)."""
    record = {
        "object_index": reflection.object_index,
        "category": reflection.category,
        "position": [float(reflection.position[0]), float(reflection.position[1])],
        "time_s": float(reflection.time_s),
        "replaced_by": reflection.replaced_by,
    }
    if reflection.first_answer is not None:
        record["first_answer"] = reflection.first_answer
    if reflection.contact_s is not None:
        record["contact_s"] = float(reflection.contact_s)
    return record


def _cut_torn_tail(path: Path) -> None:
    """Cut an incomplete last line (no newline: its writer died) off a file before appending."""
    with open(path, "rb+") as handle:
        size = handle.seek(0, os.SEEK_END)
        if size == 0:
            return
        handle.seek(size - 1)
        if handle.read(1) == b"\n":
            return
        # Walk back chunk by chunk to the last newline; everything after it is the torn record.
        end = size
        keep = 0
        while end > 0:
            start = max(0, end - (1 << 16))
            handle.seek(start)
            cut = handle.read(end - start).rfind(b"\n")
            if cut >= 0:
                keep = start + cut + 1
                break
            end = start
        handle.truncate(keep)
    warnings.warn(
        TornLineWarning(f"{path}: removed an incomplete last line before appending (its writer was interrupted?)"),
        stacklevel=3,
    )


def write_predictions(path: str | Path, plans: Iterable[Plan], append: bool = False) -> int:
    """Write plans as JSON lines, one per frame; returns how many were written.

    ``append=True`` adds to an existing file (for resumable runs), first removing a torn last line.
    Each line is flushed as it is written, and the file is fsynced at the end, so an interrupted
    run loses at most the frame in flight, and a finished call survives a power loss.
    To resume, :func:`read_predictions` the file, plan only the tokens it lacks and append those:
    a token written twice makes the file unreadable.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if append and path.exists():
            _cut_torn_tail(path)
        handle = open(path, "a" if append else "w", encoding="utf-8")
    except OSError as exc:
        raise PredictionFileError(f"cannot write predictions to {path}: {exc.strerror or exc}") from None
    count = 0
    with handle:
        for plan in plans:
            handle.write(json.dumps(plan_to_record(plan), allow_nan=False) + "\n")
            handle.flush()
            count += 1
        try:
            os.fsync(handle.fileno())
        except OSError as exc:
            raise PredictionFileError(f"cannot write predictions to {path}: {exc.strerror or exc}") from None
    return count


def remove_predictions(path: str | Path, tokens: set[str]) -> int:
    """Remove the records of ``tokens`` from a JSON-lines predictions file; returns how many went.

    For resuming: a frame whose request failed in transit is planned again, and a token may appear
    only once. The file is rewritten beside itself, fsynced and renamed over the original, so a
    kill at any moment leaves either the old file or the new one. Other lines are kept byte for byte.
    """
    path = Path(path)
    if not tokens or not path.exists():
        return 0
    kept, removed = [], 0
    for line in path.read_bytes().splitlines(keepends=True):
        try:
            record = parse(line, str(path), limits=LINE_LIMITS) if line.strip() else None
        except GptDriverError:
            record = None  # a torn line: kept, for read_predictions to judge
        token = record.get("token") if isinstance(record, dict) else None
        if token in tokens:
            removed += 1
        else:
            kept.append(line)
    if removed:
        try:
            write_bytes_atomically(path, b"".join(kept))
        except OSError as exc:
            raise PredictionFileError(f"cannot rewrite {path}: {exc.strerror or exc}") from None
    return removed


_Point = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]
_Count = Annotated[int, Field(ge=0)]


class ReflectionRecord(BaseModel):
    """A plan's self-reflection, as read (see :class:`~gptdriver.frames.plan.Reflection`)."""

    model_config = ConfigDict(strict=True, extra="ignore")

    object_index: _Count
    category: str
    position: _Point
    time_s: Annotated[FiniteNumber, Field(gt=0)]
    replaced_by: str | None = None
    first_answer: str | None = None
    contact_s: Annotated[FiniteNumber, Field(gt=0)] | None = None


class PredictionRecord(BaseModel):
    """One line of a predictions file, as read (fields gptdriver does not know are ignored)."""

    model_config = ConfigDict(strict=True, extra="ignore")

    token: Annotated[str, Field(min_length=1)]
    trajectory: Annotated[list[_Point], Field(min_length=FUTURE_STEPS, max_length=FUTURE_STEPS)] | None
    failure: str | None = None
    text: str | None = None
    meta_action: str | None = None
    notable_objects: list[str] | None = None
    prompt_tokens: _Count | None = None
    completion_tokens: _Count | None = None
    latency_s: Annotated[FiniteNumber, Field(ge=0)] | None = None
    reflection: ReflectionRecord | None = None  # files written before self-reflection have none


def _record_to_plan(record, where: str) -> Plan:
    if not isinstance(record, dict):
        raise PredictionFileError(f"{where}: expected a JSON object, got {type(record).__name__}")
    token = record.get("token")
    if not isinstance(token, str) or not token:
        raise PredictionFileError(f"{where}: 'token' must be a non-empty string, got {token!r}")
    where = f"{where} (frame {token!r})"
    if "trajectory" not in record:
        raise PredictionFileError(f"{where}: no 'trajectory' (use null for a failed frame)")
    parsed = validated(PredictionRecord, record, where, error=PredictionFileError)
    failure = parsed.failure
    if parsed.trajectory is None and failure is None:
        failure = "no trajectory (no reason given)"
    return Plan(
        token=token,
        trajectory=None if parsed.trajectory is None else np.asarray(parsed.trajectory, dtype=np.float64),
        failure=failure,
        text=parsed.text,
        meta_action=parsed.meta_action,
        notable_objects=list(parsed.notable_objects or []),
        prompt_tokens=parsed.prompt_tokens,
        completion_tokens=parsed.completion_tokens,
        latency_s=parsed.latency_s,
        reflection=None if parsed.reflection is None else _reflection(parsed.reflection),
    )


def _reflection(record: ReflectionRecord) -> Reflection:
    return Reflection(
        object_index=record.object_index,
        category=record.category,
        position=(float(record.position[0]), float(record.position[1])),
        time_s=float(record.time_s),
        replaced_by=record.replaced_by,
        first_answer=record.first_answer,
        contact_s=None if record.contact_s is None else float(record.contact_s),
    )


def read_predictions(path: str | Path) -> dict[str, Plan]:
    """Read a JSON-lines predictions file into ``{token: Plan}``.

    Blank lines are skipped. A malformed line, or a token seen twice, raises
    :class:`PredictionFileError` naming the file and line. An unparseable last line without a
    final newline is what an interrupted writer leaves: it is ignored with a :class:`TornLineWarning`.
    """
    path = Path(path)
    content = read_bytes(path, "predictions file", error=PredictionFileError)
    lines = content.split(b"\n")
    torn_candidate = not content.endswith(b"\n")
    plans: dict[str, Plan] = {}
    first_line: dict[str, int] = {}
    for number, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        is_last = number == len(lines)
        try:
            record = parse(raw, f"{path}, line {number}", limits=LINE_LIMITS, error=PredictionFileError)
        except PredictionFileError:
            if is_last and torn_candidate:
                warnings.warn(
                    TornLineWarning(
                        f"{path}, line {number}: incomplete last line ignored (its writer was interrupted?)"
                    ),
                    stacklevel=2,
                )
                break
            raise
        plan = _record_to_plan(record, f"{path}, line {number}")
        if plan.token in plans:
            raise PredictionFileError(
                f"{path}, line {number}: frame {plan.token!r} already predicted on line {first_line[plan.token]}"
            )
        plans[plan.token] = plan
        first_line[plan.token] = number
    return plans


# ---------------------------------------------------------------------------------------------
# GPT-Driver's output pickle: {token: np.array((6, 2))}
# ---------------------------------------------------------------------------------------------


def read_gptdriver_pickle(path: str | Path) -> dict[str, Plan]:
    """Read GPT-Driver's output pickle (``{token: (6, 2) array}``) into ``{token: Plan}``.

    A value that is not a (6, 2) array of finite numbers within the coordinate bound is an error
    naming its token, as the same value in a JSON-lines file is: the format has no place for a
    failure, so such a value is a broken file, not a failed plan.
    """
    path = Path(path)
    data = load_pickle(path, "GPT-Driver predictions pickle")
    if not isinstance(data, Mapping):
        raise PredictionFileError(f"{path}: expected a dict of token -> (6, 2) array, got {type(data).__name__}")
    plans = {}
    for token, value in data.items():
        if not isinstance(token, str) or not token:
            raise PredictionFileError(f"{path}: keys must be non-empty token strings, got {token!r}")
        problem = trajectory_problem(value)
        if problem:
            raise PredictionFileError(f"{path}: frame {token!r}: {problem}")
        plans[token] = Plan(token=token, trajectory=np.asarray(value, dtype=np.float64))
    return plans


def write_gptdriver_pickle(path: str | Path, plans: Iterable[Plan]) -> int:
    """Write valid plans as GPT-Driver's output pickle (float32 arrays, as its pipeline writes them).

    Failed plans have no place in that format and are left out: GPT-Driver's evaluation then counts
    them as missing. Returns how many plans were written.
    """
    path = Path(path)
    data = {}
    for plan in plans:
        if plan.trajectory is None:
            continue
        problem = trajectory_problem(plan.trajectory)
        if problem:
            raise PredictionFileError(f"plan for frame {plan.token!r}: {problem}")
        if plan.token in data:
            raise PredictionFileError(f"frame {plan.token!r} appears twice in the plans")
        data[plan.token] = np.asarray(plan.trajectory, dtype=np.float32)
    try:
        write_bytes_atomically(path, pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL))
    except OSError as exc:
        raise PredictionFileError(f"cannot write {path}: {exc.strerror or exc}") from None
    return len(data)


def read_any_predictions(path: str | Path) -> dict[str, Plan]:
    """Read a predictions file by its suffix: ``.pkl``/``.pickle`` as GPT-Driver's pickle, else JSON lines."""
    path = Path(path)
    if path.suffix.lower() in (".pkl", ".pickle"):
        return read_gptdriver_pickle(path)
    return read_predictions(path)
