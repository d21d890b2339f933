"""One planner interface, many planners (as in nuplan-devkit).

A planner turns Observations (never Frames: it must not see the ground truth) into Plans. The
baselines, the language-model planner and closed-loop driving all speak this interface. The Plan
itself is a value of the data model (:mod:`gptdriver.frames.plan`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Frame, Observation


class Planner(ABC):
    """Plans 6 waypoints from what a vehicle perceives.

    Subclasses set ``name`` and implement :meth:`plan`. Learned planners also implement
    :meth:`fit` (training on Frames, which hold the ground truth) and save/load.
    """

    name: str = "planner"

    @abstractmethod
    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        """One Plan per observation, in order."""

    def fit(self, frames: Sequence[Frame]) -> Planner:
        """Train on frames; planners with nothing to learn return themselves."""
        return self

    @staticmethod
    def observations(frames: Sequence[Frame]) -> list[Observation]:
        """What planners are given: the observation half of each frame."""
        return [frame.observation for frame in frames]
