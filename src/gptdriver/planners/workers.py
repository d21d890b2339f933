"""Planning in several processes at once: one planner per worker, one torch thread each.

A small model decoding on a CPU runs thousands of tiny operations per answer. Split over two
OpenMP threads, each operation waits for both threads to meet, and on a machine with anything
else running one of them is often descheduled: batched decoding with two threads then ran at a
seventh of one thread's speed, while large prefill matrices still gained (see docs/speed.md). So
each worker decodes with one thread, and the cores are used by running one worker per core.

:class:`PlannerPool` is itself a :class:`~gptdriver.frames.plan.Planner`: each ``plan`` call
splits its observations into contiguous chunks and returns the plans in the order given, so
whoever writes them (``plan``'s resumable predictions file) sees no difference. Each process
takes the next chunk from the front as soon as it is free, and the planner this process already
holds (``local``), if given, takes chunks from the back: one process fewer to start, one model
fewer in memory, and while a worker starts (imports, the model: several seconds) this process
plans alone. Chunks of one decoding batch are the batches one process decodes, so the answers do
not depend on the number of workers or on which of them planned a chunk.
Workers die with the pool's process, however it ends (:func:`gptdriver.workers.process_pool`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool

from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Observation
from gptdriver.planners.base import Planner
from gptdriver.workers import process_pool


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# A worker's start (imports, the model) costs several seconds: about what planning a hundred frames
# or so costs one process (docs/speed.md, "Threads and workers").
FRAMES_PER_WORKER = 128
# Each planning round waits for its slowest worker, so a round gives every worker several batches:
# their times even out. With one batch a worker, two workers planned greedy answers at 14.7 plans/s;
# with four, 21.1 (docs/speed.md, "Threads and workers").
BATCHES_PER_WORKER_ROUND = 4


def default_workers(device: str, frames: int) -> int:
    """One worker per core on a CPU, but only as many as have ``FRAMES_PER_WORKER`` frames each to
    plan; one on a GPU."""
    if device != "cpu":
        return 1
    return max(1, min(available_cores(), frames // FRAMES_PER_WORKER))


_planner: Planner | None = None  # the worker process's own planner


def _start_worker(load: Callable[[], Planner], threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    global _planner
    _planner = load()


def _plan_shard(observations: list[Observation]):
    """The shard's plans with the worker's planner, and the decoding counters they cost (or None)."""
    return _plan_counted(_planner, observations)


def _plan_counted(planner: Planner, observations: list[Observation]):
    """``planner``'s plans, and the decoding counters they cost, where it keeps them (language-model
    planners; else None)."""
    backend = getattr(planner, "backend", None)
    if getattr(backend, "stats", None) is not None:
        backend.stats = type(backend.stats)()
    return planner.plan(observations), getattr(backend, "stats", None)


class _Chunks:
    """Hands out chunk indices, from the front to worker processes and from the back to this
    process, each once, until none are left or :meth:`stop` is called."""

    def __init__(self, count: int):
        self._lock = threading.Lock()
        self._front, self._back = 0, count

    def front(self) -> int | None:
        with self._lock:
            if self._front >= self._back:
                return None
            self._front += 1
            return self._front - 1

    def back(self) -> int | None:
        with self._lock:
            if self._front >= self._back:
                return None
            self._back -= 1
            return self._back

    def stop(self) -> None:
        with self._lock:
            self._front = self._back


class PlannerPool(Planner):
    """Plans with ``workers`` processes, each holding the planner ``load()`` returns (``load``
    must be picklable: a module-level function or a ``functools.partial`` of one).

    threads: torch threads per worker.
    local: a planner this process holds, the same as ``load()`` returns; it plans here, so only
        ``workers - 1`` processes start (none for one worker).
    chunk: observations a worker plans at a time (None: each call is split evenly, one part a worker).
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        load: Callable[[], Planner],
        workers: int,
        *,
        threads: int = 1,
        name: str | None = None,
        local: Planner | None = None,
        chunk: int | None = None,
    ):
        if workers < 1:
            raise GptDriverError(f"workers must be at least 1, got {workers}")
        if threads < 1:
            raise GptDriverError(f"threads per worker must be at least 1, got {threads}")
        self.workers = workers
        self.name = name or "planner-pool"
        self.stats = None  # the workers' decoding counters, summed, where their planners keep them
        if chunk is not None and chunk < 1:
            raise GptDriverError(f"a worker's chunk must be at least 1 observation, got {chunk}")
        self._local, self._chunk = local, chunk
        self._processes = workers - (local is not None)
        self._pool = None
        if self._processes:
            self._pool = process_pool(self._processes, initializer=_start_worker, initargs=(load, threads))
            # Start every process now, from this thread: a worker dies with the thread that started
            # it (gptdriver.workers), and the threads that later hand out chunks end with each call.
            for _ in range(self._processes):
                self._pool.submit(os.getpid)

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        observations = list(observations)
        if not observations:
            return []
        size = self._chunk or -(-len(observations) // self.workers)  # ceiling: the last part is the smallest
        chunks = [observations[i : i + size] for i in range(0, len(observations), size)]
        queue = _Chunks(len(chunks))
        results: list = [None] * len(chunks)
        failures: list[BaseException] = []

        def dispatch() -> None:  # one thread per process, keeping one chunk in flight
            try:
                while (index := queue.front()) is not None:
                    results[index] = self._pool.submit(_plan_shard, chunks[index]).result()
            except BaseException as error:  # re-raised in the calling thread below
                failures.append(error)
                queue.stop()

        threads = [threading.Thread(target=dispatch, daemon=True) for _ in range(self._processes)]
        for thread in threads:
            thread.start()
        try:
            while self._local is not None and (index := queue.back()) is not None:
                results[index] = _plan_counted(self._local, chunks[index])
        except BaseException:
            queue.stop()
            raise
        finally:
            for thread in threads:
                thread.join()  # at most the chunks in flight
        if failures:
            if isinstance(failures[0], BrokenProcessPool):
                raise GptDriverError(
                    "a planning worker died (out of memory, killed, or its planner failed to load); "
                    "rerun with --workers 1 to see why"
                ) from None
            raise failures[0]
        plans: list[Plan] = []
        for chunk_plans, stats in results:
            plans += chunk_plans
            if stats is not None:
                self.stats = self.stats or type(stats)()
                self.stats.add(stats)
        return plans

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
