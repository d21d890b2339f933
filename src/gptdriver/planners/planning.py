"""Planning a dataset split into a predictions file, resumably, with any :class:`Planner`.

The file is JSON lines in :mod:`gptdriver.evaluation.predictions`' format, one record per frame,
in frame order. Each batch's records are appended line by line and fsynced, so a run killed at any
moment leaves whole records (and at worst one torn last line, which the next run cuts off). A rerun reads the records already there, skips those frames and plans the rest in the same
batches, so the file it finishes is the one an uninterrupted run writes.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from gptdriver.errors import GptDriverError
from gptdriver.evaluation.predictions import TornLineWarning, read_predictions, write_predictions
from gptdriver.frames.types import Frame
from gptdriver.planners.base import Plan, Planner


def done_tokens(path: Path) -> set[str]:
    """Tokens already planned in ``path`` (none when it does not exist); cuts a torn last line."""
    if not path.exists():
        return set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TornLineWarning)  # said once, below, when it is cut off
        plans = read_predictions(path)
    # Appending nothing cuts a torn last line (with a warning), so the next batch starts on a fresh line.
    write_predictions(path, [], append=True)
    return set(plans)


def plan_to_file(
    planner: Planner,
    frames: Sequence[Frame],
    out: str | Path,
    *,
    batch_size: int = 32,
    on_batch: Callable[[list[Plan]], None] | None = None,
) -> tuple[int, int]:
    """Plan every frame not yet in ``out``, appending batch by batch. Returns (planned now, skipped
    as already done). ``on_batch`` sees each batch's plans (for progress bars)."""
    if batch_size < 1:
        raise GptDriverError(f"batch size must be at least 1, got {batch_size}")
    out = Path(out)
    if out.is_dir():
        raise GptDriverError(f"{out} is a directory; --out takes a .jsonl file")
    out.parent.mkdir(parents=True, exist_ok=True)
    done = done_tokens(out)
    remaining = [frame for frame in frames if frame.token not in done]
    for start in range(0, len(remaining), batch_size):
        batch = remaining[start : start + batch_size]
        plans = planner.plan([frame.observation for frame in batch])
        write_predictions(out, plans, append=True)
        if on_batch is not None:
            on_batch(plans)
    return len(remaining), len(frames) - len(remaining)
