"""Planning a dataset split into a predictions file, resumably, with any :class:`Planner`.

The file is JSON lines in :mod:`gptdriver.dataset.predictions`' format, one record per frame,
in frame order. Each batch's records are appended line by line and fsynced, so a run killed at any
moment leaves whole records (and at worst one torn last line, which the next run cuts off). A rerun
reads the records already there, skips those frames and plans the rest in the same batches.

Resuming means finished work only: a frame whose request failed in transit (network, 5xx, timeout;
see :attr:`~gptdriver.frames.plan.Plan.transport_failed`) is stored as a failure, so a run that
stops there is still scored honestly, but the next run removes its record and plans it again
(``retry_failed``). A failure of the model's own answer is final.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from gptdriver.dataset.predictions import TornLineWarning, read_predictions, remove_predictions, write_predictions
from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Frame
from gptdriver.partials import sweep_stale_partials
from gptdriver.planners.base import Planner


@dataclass
class PlanningOutcome:
    """What :func:`plan_to_file` did.

    planned: frames planned by this call (retried ones included); skipped: frames already done;
    retried: frames whose earlier request had failed in transit, planned again;
    transport_failures: this call's plans whose request failed in transit (a rerun retries them).
    """

    planned: int = 0
    skipped: int = 0
    retried: int = 0
    transport_failures: list[Plan] = field(default_factory=list)


def done_plans(path: Path) -> dict[str, Plan]:
    """The plans already in ``path`` (none when it does not exist); cuts a torn last line."""
    if not path.exists():
        return {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TornLineWarning)  # said once, below, when it is cut off
        plans = read_predictions(path)
    # Appending nothing cuts a torn last line (with a warning), so the next batch starts on a fresh line.
    write_predictions(path, [], append=True)
    return plans


def plan_to_file(
    planner: Planner,
    frames: Sequence[Frame],
    out: str | Path,
    *,
    batch_size: int = 32,
    retry_failed: bool = True,
    on_batch: Callable[[list[Plan]], None] | None = None,
) -> PlanningOutcome:
    """Plan every frame not yet in ``out``, appending batch by batch. ``retry_failed`` plans again
    the frames whose request failed in transit before (their old records are removed first).
    ``on_batch`` sees each batch's plans (for progress bars)."""
    if batch_size < 1:
        raise GptDriverError(f"batch size must be at least 1, got {batch_size}")
    out = Path(out)
    if out.is_dir():
        raise GptDriverError(f"{out} is a directory; --out takes a .jsonl file")
    out.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_partials(out)
    done = done_plans(out)
    wanted = {frame.token for frame in frames}
    retry = {token for token, plan in done.items() if retry_failed and plan.transport_failed and token in wanted}
    outcome = PlanningOutcome(retried=remove_predictions(out, retry))
    remaining = [frame for frame in frames if frame.token not in done or frame.token in retry]
    for start in range(0, len(remaining), batch_size):
        batch = remaining[start : start + batch_size]
        plans = planner.plan([frame.observation for frame in batch])
        write_predictions(out, plans, append=True)
        outcome.transport_failures += [plan for plan in plans if plan.transport_failed]
        if on_batch is not None:
            on_batch(plans)
    outcome.planned, outcome.skipped = len(remaining), len(frames) - len(remaining)
    return outcome


def transport_failure_message(outcome: PlanningOutcome, rerun: str) -> str | None:
    """The one-line error for a run whose requests failed in transit (None when none did):
    how many, the first reason, and how to retry them."""
    failures = outcome.transport_failures
    if not failures:
        return None
    return (
        f"{len(failures)} of {outcome.planned} frames planned in this run failed for a transport reason "
        f"(first: {failures[0].failure}); they are stored as failures and retried by rerunning: {rerun}"
    )
