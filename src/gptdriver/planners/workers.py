"""Planning in several processes at once: one planner per worker, one torch thread each.

A small model decoding on a CPU runs thousands of tiny operations per answer. Split over two
OpenMP threads, each operation waits for both threads to meet, and on a machine with anything
else running one of them is often descheduled: batched decoding with two threads then ran at a
seventh of one thread's speed, while large prefill matrices still gained (see docs/speed.md). So
each worker decodes with one thread, and the cores are used by running one worker per core.

:class:`PlannerPool` is itself a :class:`~gptdriver.frames.plan.Planner`: each ``plan`` call
splits its observations into contiguous shards, one per worker, and returns the plans in the
order given, so whoever writes them (``plan``'s resumable predictions file) sees no difference.
Workers die with the pool's process, however it ends (:func:`gptdriver.workers.process_pool`).
"""

from __future__ import annotations

import os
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


def _backend_stats():
    """The worker planner's decoding counters, where it keeps them (language-model planners)."""
    return getattr(getattr(_planner, "backend", None), "stats", None)


def _plan_shard(observations: list[Observation]):
    """The shard's plans, and the decoding counters they cost (or None)."""
    stats = _backend_stats()
    if stats is not None:
        _planner.backend.stats = type(stats)()
    return _planner.plan(observations), _backend_stats()


class PlannerPool(Planner):
    """Plans with ``workers`` processes, each holding the planner ``load()`` returns (``load``
    must be picklable: a module-level function or a ``functools.partial`` of one).

    threads: torch threads per worker.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, load: Callable[[], Planner], workers: int, *, threads: int = 1, name: str | None = None):
        if workers < 1:
            raise GptDriverError(f"workers must be at least 1, got {workers}")
        if threads < 1:
            raise GptDriverError(f"threads per worker must be at least 1, got {threads}")
        self.workers = workers
        self.name = name or "planner-pool"
        self.stats = None  # the workers' decoding counters, summed, where their planners keep them
        self._pool = process_pool(workers, initializer=_start_worker, initargs=(load, threads))

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        observations = list(observations)
        if not observations:
            return []
        size = -(-len(observations) // self.workers)  # ceiling: every worker but the last gets as many
        shards = [observations[i : i + size] for i in range(0, len(observations), size)]
        plans: list[Plan] = []
        try:
            for shard_plans, stats in self._pool.map(_plan_shard, shards):
                plans += shard_plans
                if stats is not None:
                    self.stats = self.stats or type(stats)()
                    self.stats.add(stats)
        except BrokenProcessPool:
            raise GptDriverError(
                "a planning worker died (out of memory, killed, or its planner failed to load); "
                "rerun with --workers 1 to see why"
            ) from None
        return plans

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
