"""One safe way to read JSON that gptdriver did not write itself: files and request bodies.

Python's ``json`` module trusts its input: arrays nested 200,000 deep raise a RecursionError, a
5,000-digit integer a ValueError, ``1e999`` becomes ``inf`` and ``NaN`` is accepted. Here every
such input, and every value of the wrong type, becomes one :class:`~gptdriver.errors.GptDriverError`
line that names the file (or request) and the field:

* :func:`parse` bounds the size, the nesting depth and the length of integers, and refuses
  ``NaN``, ``Infinity`` and numbers that overflow a float;
* :func:`read` does the same for a file, turning missing or unreadable files into such lines;
* :func:`validated` checks the parsed value against a pydantic model (the types at a boundary).

:data:`Coordinate` is the pydantic type of a position or extent in metres: a finite real number
(never a boolean or a string) within :data:`COORDINATE_BOUND_M` of the ego.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, Field, ValidationError

from gptdriver.errors import GptDriverError

# No position of a driving scene lies 10 km from the ego; a coordinate beyond is an error, not a plan.
COORDINATE_BOUND_M = 1e4

Coordinate = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-COORDINATE_BOUND_M, le=COORDINATE_BOUND_M)]
FiniteNumber = Annotated[float, Field(strict=True, allow_inf_nan=False)]

Model = TypeVar("Model", bound=BaseModel)


@dataclass(frozen=True)
class JsonLimits:
    """What a JSON document may be: at most ``max_bytes`` long, nested at most ``max_depth`` deep,
    with integers of at most ``max_int_digits`` digits (counts and seeds need far fewer)."""

    max_bytes: int = 256 << 20
    max_depth: int = 64
    max_int_digits: int = 30


DEFAULT_LIMITS = JsonLimits()


class _Refused(ValueError):
    """A number the hooks below refuse while the decoder runs."""


def _hooks(limits: JsonLimits) -> dict:
    def bounded_int(text: str) -> int:
        if len(text.lstrip("-")) > limits.max_int_digits:
            raise _Refused(f"an integer of {len(text.lstrip('-'))} digits (at most {limits.max_int_digits})")
        return int(text)

    def finite_float(text: str) -> float:
        value = float(text)
        if value in (float("inf"), float("-inf")):
            raise _Refused(f"the number {text[:20]}{'...' if len(text) > 20 else ''} is beyond a float's range")
        return value

    def no_constant(name: str):
        raise _Refused(f"{name} is not a JSON number")

    return {"parse_int": bounded_int, "parse_float": finite_float, "parse_constant": no_constant}


def _depth(value: Any) -> int:
    """How deeply arrays and objects nest in ``value`` (0 for a scalar), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in children)
    return deepest


def parse(
    data: bytes | str,
    where: str,
    *,
    what: str | None = None,
    limits: JsonLimits = DEFAULT_LIMITS,
    error: type[GptDriverError] = GptDriverError,
) -> Any:
    """The value of a JSON document, within ``limits``; ``where`` names it in the error (a file,
    a file and line, a request) and ``what`` says what it should have been ("split file").
    Raises ``error`` (a GptDriverError) with one line saying why."""

    def refused(reason: str) -> GptDriverError:
        return error(f"{where}: unreadable {what}: {reason}" if what else f"{where}: {reason}")

    if len(data) > limits.max_bytes:
        raise refused(f"{len(data)} bytes of JSON, more than the {limits.max_bytes} allowed")
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        value = json.loads(text, **_hooks(limits))
    except UnicodeDecodeError as exc:
        raise refused(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except RecursionError:
        raise refused(f"not valid JSON (nested deeper than {limits.max_depth} levels)") from None
    except ValueError as exc:  # json.JSONDecodeError, the hooks' refusals, int() of a huge integer
        raise refused(f"not valid JSON ({exc})") from None
    if _depth(value) > limits.max_depth:
        raise refused(f"not valid JSON (nested deeper than {limits.max_depth} levels)")
    return value


def read(
    path: str | Path,
    what: str,
    *,
    limits: JsonLimits = DEFAULT_LIMITS,
    error: type[GptDriverError] = GptDriverError,
) -> Any:
    """The value of the JSON file at ``path`` (a ``what``: "manifest", "split file", ...)."""
    data = read_bytes(path, what, max_bytes=limits.max_bytes, error=error)
    return parse(data, str(path), what=what, limits=limits, error=error)


def read_bytes(
    path: str | Path, what: str, *, max_bytes: int | None = None, error: type[GptDriverError] = GptDriverError
) -> bytes:
    """The bytes of the file at ``path`` (a ``what``), every failure a one-line ``error``."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if max_bytes is not None and size > max_bytes:
            raise error(f"{path}: {size} bytes, more than the {max_bytes} a {what} may have")
        return path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, expected a {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def field_path(location: tuple) -> str:
    """A pydantic error location as one field name: ``counts.frames``, ``trajectory[2][0]``."""
    text = ""
    for part in location:
        text += f"[{part}]" if isinstance(part, int) else f".{part}" if text else str(part)
    return text or "value"


_JSON_TYPES = {
    dict: "an object",
    list: "an array",
    str: "a string",
    bool: "a boolean",
    int: "a number",
    float: "a number",
}


def _json_type(value: Any) -> str:
    return "null" if value is None else _JSON_TYPES.get(type(value), type(value).__name__)


def validation_problem(exc: ValidationError) -> str:
    """The first problem of a pydantic error as ``field 'x': why, got ...`` (and how many more)."""
    problems = exc.errors(include_url=False)
    first = problems[0]
    # pydantic names its model classes ("instance of _Manifest"); the user wrote JSON.
    message = "Input should be a JSON object" if first["type"] in ("model_type", "dict_type") else first["msg"]
    got = f", got {_json_type(first['input'])}" if first["type"].endswith("_type") and "input" in first else ""
    more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
    return f"field {field_path(first['loc'])!r}: {message}{got}{more}"


def validated(model: type[Model], value: Any, where: str, *, error: type[GptDriverError] = GptDriverError) -> Model:
    """``value`` checked against ``model``; a mismatch is one line naming ``where`` and the field."""
    try:
        return model.model_validate(value)
    except ValidationError as exc:
        raise error(f"{where}: {validation_problem(exc)}") from None
