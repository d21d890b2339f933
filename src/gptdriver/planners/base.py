"""One planner interface, many planners (as in nuplan-devkit).

A planner turns Observations (never Frames: it must not see the ground truth) into Plans. The
baselines, the language-model planner and closed-loop driving all speak this interface.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gptdriver.frames.types import Frame, Observation

# A failure reason starting "backend_error:" means the request never got an answer (network, 5xx,
# timeout, a refused key): the frame was not planned, so a resumed run asks again. Any other
# failure is the model's answer (unparseable, wrong shape) and is final.
TRANSPORT_FAILURE = "backend_error"


@dataclass
class Plan:
    """A planner's answer for one observation.

    trajectory: (6, 2) ego frame, x right, y forward, metres, at 0.5 s .. 3 s; None when the
        planner failed on this frame (then ``failure`` says why). Failures are never dropped:
        evaluation fills them with a declared fallback and reports their share.
    text: the generated text, for language-model planners.
    meta_action, notable_objects: parsed reasoning, where the planner gives it.
    prompt_tokens, completion_tokens: token counts, where a model was called.
    latency_s: wall time spent on this frame (a batch's time shared equally by its frames).
    """

    token: str
    trajectory: np.ndarray | None
    failure: str | None = None
    text: str | None = None
    meta_action: str | None = None
    notable_objects: list[str] = field(default_factory=list)
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    latency_s: float | None = None

    @property
    def valid(self) -> bool:
        return self.trajectory is not None

    @property
    def transport_failed(self) -> bool:
        """The request for this frame failed before any answer (see ``TRANSPORT_FAILURE``)."""
        return self.trajectory is None and (self.failure or "").startswith(f"{TRANSPORT_FAILURE}:")


class Planner(ABC):
    """Plans 6 waypoints from what a vehicle perceives.

    Subclasses set ``name`` and implement :meth:`plan`. Learned planners also implement
    :meth:`fit` (training on Frames, which hold the ground truth) and save/load.
    """

    name: str = "planner"

    @abstractmethod
    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        """One Plan per observation, in order."""

    def fit(self, frames: Sequence[Frame]) -> "Planner":
        """Train on frames; planners with nothing to learn return themselves."""
        return self

    @staticmethod
    def observations(frames: Sequence[Frame]) -> list[Observation]:
        """What planners are given: the observation half of each frame."""
        return [frame.observation for frame in frames]
