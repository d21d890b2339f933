"""Fault injection, for testing clients against a misbehaving server. Off unless asked for.

A :class:`FaultInjector` holds a queue of faults; each request to a ``/v1/`` endpoint takes the
next one (requests after the queue runs dry are served normally):

* ``slow(seconds)``: answer normally, but only after ``seconds`` (client timeouts);
* ``status(code, retry_after_s)``: answer with an OpenAI-style error of that HTTP status, with a
  Retry-After header when given (rate limits, server errors);
* ``malformed()``: answer 200 with a truncated JSON body.

The same plan can be written as text (for ``gptdriver serve --faults`` or the
``GPTDRIVER_SERVE_FAULTS`` variable): comma-separated ``slow:SECONDS``, ``status:CODE``,
``status:CODE:RETRY_AFTER`` and ``malformed``, e.g. ``status:429:1,status:500,slow:5,malformed``.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from gptdriver.errors import GptDriverError

FAULTS_VARIABLE = "GPTDRIVER_SERVE_FAULTS"

FaultKind = Literal["slow", "status", "malformed"]


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    seconds: float = 0.0
    status_code: int = 500
    retry_after_s: float | None = None


def slow(seconds: float) -> Fault:
    return Fault("slow", seconds=seconds)


def status(code: int, retry_after_s: float | None = None) -> Fault:
    return Fault("status", status_code=code, retry_after_s=retry_after_s)


def malformed() -> Fault:
    return Fault("malformed")


class FaultInjector:
    """A thread-safe queue of faults, taken one per request; counts what it injected."""

    def __init__(self, faults: Iterable[Fault] = ()):
        self._queue: deque[Fault] = deque(faults)
        self._lock = threading.Lock()
        self.injected: list[Fault] = []

    def add(self, *faults: Fault) -> None:
        with self._lock:
            self._queue.extend(faults)

    def take(self) -> Fault | None:
        with self._lock:
            if not self._queue:
                return None
            fault = self._queue.popleft()
            self.injected.append(fault)
            return fault

    def pending(self) -> int:
        with self._lock:
            return len(self._queue)

    @staticmethod
    def parse(spec: str) -> FaultInjector:
        """A fault plan from its text form (see the module docstring)."""
        faults = []
        for item in (part.strip() for part in spec.split(",")):
            if not item:
                continue
            name, *args = item.split(":")
            try:
                if name == "slow" and len(args) == 1 and float(args[0]) >= 0:
                    faults.append(slow(float(args[0])))
                elif name == "status" and len(args) in (1, 2) and 400 <= int(args[0]) <= 599:
                    faults.append(status(int(args[0]), float(args[1]) if len(args) == 2 else None))
                elif name == "malformed" and not args:
                    faults.append(malformed())
                else:
                    raise ValueError
            except ValueError:
                raise GptDriverError(
                    f"fault {item!r}: expected slow:SECONDS, status:CODE (400-599), status:CODE:RETRY_AFTER "
                    "or malformed"
                ) from None
        return FaultInjector(faults)
