"""Scoring predictions files on a dataset split: what ``evaluate``, ``report`` and ``viz`` share.

Every frame of the split counts (see :func:`~gptdriver.evaluation.evaluate.evaluate_plans`); with
``sample`` N only an even spread of N frames is scored, the same N frames as ``plan --sample N``,
and the plans for the split's other frames are set aside, not counted as "outside the split".
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from gptdriver.errors import GptDriverError, GptDriverWarning


@dataclass(frozen=True)
class ScoredFrames:
    """frames: the frames scored; left_out: tokens of the split's frames that ``sample`` left out."""

    frames: list
    left_out: frozenset = frozenset()

    @property
    def split_size(self) -> int:
        return len(self.frames) + len(self.left_out)


def split_frames(data: str | Path, split: str, sample: int | None = None) -> ScoredFrames:
    """The frames of ``split`` to score: all of them, or an even spread of ``sample``."""
    from gptdriver.dataset import even_spread, load_dataset

    frames = load_dataset(data).split(split)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to evaluate")
    if sample is None or sample >= len(frames):
        return ScoredFrames(frames)
    chosen = even_spread(frames, sample)
    kept = {frame.token for frame in chosen}
    return ScoredFrames(chosen, frozenset(frame.token for frame in frames if frame.token not in kept))


def read_plans_for(pred: str | Path, frames) -> dict:
    """The plans of a predictions file (.jsonl or GPT-Driver's .pkl) by token, with a
    :class:`~gptdriver.errors.GptDriverWarning` when none of them is for one of ``frames``: then
    every frame counts invalid. (A torn last line, from an interrupted writer, is a warning too.)"""
    from gptdriver.dataset.predictions import read_any_predictions

    plans = read_any_predictions(pred)
    scored = {frame.token for frame in frames}
    if not plans:
        warnings.warn(
            f"{pred}: holds no plans; all {len(scored)} frames count as invalid (missing)",
            GptDriverWarning,
            stacklevel=2,
        )
    elif scored.isdisjoint(plans):
        warnings.warn(
            f"{pred}: none of its {len(plans)} plans is for one of the {len(scored)} frames; "
            "they all count as invalid (missing)",
            GptDriverWarning,
            stacklevel=2,
        )
    return plans


def score_predictions(
    scored: ScoredFrames,
    pred: str | Path,
    *,
    convention: str = "uniad",
    collision: str = "grid",
    snap_below_m: float = 0.0,
):
    """The :class:`~gptdriver.evaluation.evaluate.EvaluationResult` of a predictions file on ``scored``."""
    from gptdriver.evaluation.evaluate import evaluate_plans

    plans = {token: plan for token, plan in read_plans_for(pred, scored.frames).items() if token not in scored.left_out}
    result = evaluate_plans(scored.frames, plans, convention=convention, collision=collision, snap_below_m=snap_below_m)
    if result.frames == 0:
        raise GptDriverError("no frame of the split has a complete 6-step human future; there is nothing to score")
    return result
