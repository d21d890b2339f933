"""How far a planner's metrics would move on other scenes: a bootstrap over whole scenes.

Frames of one scene are correlated (the same road, traffic and driver, 0.5 s apart), so resampling
frames would give intervals far too narrow. Each resample draws the scenes with replacement and
keeps all their frames. Differences between planners are paired: the same drawn scenes for every
planner, so what the scenes share cancels out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import EvaluationResult
from gptdriver.evaluation.metrics import Convention, per_frame_by_horizon

DEFAULT_RESAMPLES = 2000


@dataclass(frozen=True)
class Interval:
    """A mean over frames and its 95 % interval over resampled scenes."""

    mean: float
    low: float
    high: float

    def to_dict(self) -> dict:
        return {"mean": self.mean, "low": self.low, "high": self.high}


@dataclass(frozen=True)
class SceneSpread:
    """One planner's avg L2 (m) and avg collision (%) with their intervals, and its differences
    from the reference planner's (None for the reference itself)."""

    scenes: int
    l2: Interval
    collision: Interval
    l2_difference: Interval | None
    collision_difference: Interval | None

    def to_dict(self) -> dict:
        return {
            "scenes": self.scenes,
            "l2_avg": self.l2.to_dict(),
            "collision_avg": self.collision.to_dict(),
            "l2_avg_difference": None if self.l2_difference is None else self.l2_difference.to_dict(),
            "collision_avg_difference": None
            if self.collision_difference is None
            else self.collision_difference.to_dict(),
        }


def per_frame_averages(result: EvaluationResult) -> tuple[np.ndarray, np.ndarray]:
    """(F,) avg L2 in metres and (F,) avg collision in percent of each frame, in ``result.tokens``
    order: the mean over 1, 2 and 3 s in the result's convention (their mean is the headline avg)."""
    convention = Convention(result.convention)
    l2 = per_frame_by_horizon(result.l2_steps, convention, reduce_any=False).mean(axis=1)
    collided = per_frame_by_horizon(result.collision_steps, convention, reduce_any=convention is Convention.ANY)
    return l2, 100.0 * collided.mean(axis=1)


def scene_means(values: np.ndarray, scenes: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """(resamples, K) means of the K columns of ``values`` (F, K) over frames, each resample drawing
    the scenes of ``scenes`` (F,) with replacement (the same draws for every column)."""
    names, index = np.unique(scenes, return_inverse=True)
    sums = np.stack([np.bincount(index, weights=column, minlength=len(names)) for column in values.T], axis=1)
    counts = np.bincount(index, minlength=len(names))
    draws = np.random.default_rng(seed).integers(0, len(names), size=(resamples, len(names)))
    return sums[draws].sum(axis=1) / counts[draws].sum(axis=1)[:, None]


def scene_spread(
    results: Mapping[str, EvaluationResult],
    scene_of: Mapping[str, str],
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> dict[str, SceneSpread]:
    """Per planner, its :class:`SceneSpread`; the first planner of ``results`` is the reference.

    All planners must have been evaluated on the same frames. ``scene_of`` maps a frame token to its
    scene.
    """
    if resamples < 1:
        raise GptDriverError(f"the scene bootstrap needs at least 1 resample, got {resamples}")
    names = list(results)
    if not names or not results[names[0]].tokens:
        return {}
    tokens = results[names[0]].tokens
    for name in names[1:]:
        if results[name].tokens != tokens:
            raise GptDriverError(
                f"planner {name!r} was evaluated on other frames than {names[0]!r}; a paired bootstrap needs the same"
            )
    missing = [token for token in tokens if token not in scene_of]
    if missing:
        raise GptDriverError(f"frame {missing[0]}: no scene for the bootstrap ({len(missing)} frames without one)")
    scenes = np.array([scene_of[token] for token in tokens])
    averages = [per_frame_averages(results[name]) for name in names]
    columns = np.stack([column for pair in averages for column in pair], axis=1)  # l2, collision per planner
    means = scene_means(columns, scenes, resamples, seed)
    spread = {}
    for position, name in enumerate(names):
        l2, collision = 2 * position, 2 * position + 1
        spread[name] = SceneSpread(
            scenes=len(set(scenes.tolist())),
            l2=_interval(columns[:, l2], means[:, l2]),
            collision=_interval(columns[:, collision], means[:, collision]),
            l2_difference=None
            if position == 0
            else _interval(columns[:, l2] - columns[:, 0], means[:, l2] - means[:, 0]),
            collision_difference=None
            if position == 0
            else _interval(columns[:, collision] - columns[:, 1], means[:, collision] - means[:, 1]),
        )
    return spread


def _interval(per_frame: np.ndarray, resampled: np.ndarray) -> Interval:
    low, high = np.percentile(resampled, [2.5, 97.5])
    return Interval(float(per_frame.mean()), float(low), float(high))
