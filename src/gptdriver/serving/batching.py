"""Merge concurrent requests into batches for a local backend.

A local model answers a batch of 8 prompts in little more time than one, and it is not safe to
call from many threads at once. :class:`BatchingBackend` is a thread-safe :class:`TextBackend`:
each ``complete`` call (from a server request thread) joins a queue; one worker thread takes what
has arrived within a short window (up to ``max_batch`` prompts), calls the wrapped backend once per
reasoning flag, and hands each caller its own completions.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from gptdriver.language.chat import ChatPrompt, Completion
from gptdriver.planners.lm.backend import TextBackend


@dataclass
class _Job:
    prompts: list[ChatPrompt]
    reasoning: bool
    done: threading.Event = field(default_factory=threading.Event)
    result: list[Completion] | None = None
    error: BaseException | None = None


class BatchingBackend:
    """Wraps ``backend``; use as a context manager (or call :meth:`start` and :meth:`close`).

    max_batch: prompts per call to the wrapped backend (a single larger request is sent whole).
    max_wait_s: how long the worker waits for more requests once one has arrived.
    """

    def __init__(self, backend: TextBackend, max_batch: int = 8, max_wait_s: float = 0.005):
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        self.backend = backend
        self.name = backend.name
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.batch_sizes: list[int] = []  # prompts per call to the wrapped backend, for inspection
        self._queue: queue.Queue[_Job] = queue.Queue()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None

    def start(self) -> BatchingBackend:
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="batching-backend", daemon=True)
            self._worker.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=30)
            self._worker = None

    def __enter__(self) -> BatchingBackend:
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.close()

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        if self._worker is None or self._stop.is_set():
            raise RuntimeError("BatchingBackend is not running; use it as a context manager")
        job = _Job(list(prompts), reasoning)
        worker = self._worker
        self._queue.put(job)
        while not job.done.wait(timeout=0.5):
            if not worker.is_alive():  # it stopped between our check and our put
                raise RuntimeError("the server is shutting down")
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                first = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            jobs = [first]
            size = len(first.prompts)
            deadline = time.monotonic() + self.max_wait_s
            while size < self.max_batch:
                try:
                    job = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                jobs.append(job)
                size += len(job.prompts)
            for reasoning in (True, False):
                group = [job for job in jobs if job.reasoning is reasoning]
                if group:
                    self._run(group, reasoning)
        # Nobody may wait forever on a job queued as we stopped.
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            job.error = RuntimeError("the server is shutting down")
            job.done.set()

    def _run(self, jobs: list[_Job], reasoning: bool) -> None:
        prompts = [prompt for job in jobs for prompt in job.prompts]
        try:
            completions = self.backend.complete(prompts, reasoning=reasoning)
            if len(completions) != len(prompts):
                raise RuntimeError(f"{self.name} returned {len(completions)} completions for {len(prompts)} prompts")
            self.batch_sizes.append(len(prompts))
            start = 0
            for job in jobs:
                job.result = completions[start : start + len(job.prompts)]
                start += len(job.prompts)
        except Exception as exc:  # handed to every caller of the batch
            for job in jobs:
                job.error = exc
        finally:
            for job in jobs:
                job.done.set()
