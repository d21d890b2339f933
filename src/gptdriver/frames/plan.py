"""A planner's answer for one observation: the value every planner returns and evaluation scores.

It lives beside the Frames it answers, below the planners, so that the files that store plans
(:mod:`gptdriver.dataset.predictions`) and the evaluation read it without importing any planner.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

# A failure reason starting "backend_error:" means the request never got an answer (network, 5xx,
# timeout, a refused key): the frame was not planned, so a resumed run asks again. Any other
# failure is the model's answer (unparseable, wrong shape) and is final.
TRANSPORT_FAILURE = "backend_error"


@dataclass(frozen=True)
class Reflection:
    """What the planner's self-reflection did to an answer that collided with a predicted object.

    object_index: the object among the Observation's objects; category: its category.
    position: (x, y) its predicted centre at the collision, ego frame metres.
    time_s: seconds from now to the first contact (checked every 0.1 s; past 3 s while the ego
        brakes to stop after the plan).
    replaced_by: what the plan follows instead (``second turn``, ``meta action ...``, ``sample K``,
        ``braking 2 m/s^2``, ``constant velocity``, a candidate source's name); None when nothing
        checked met the objects later than the answer, and the answer was kept.
    first_answer: the colliding answer's text, where a second turn replaced it.
    contact_s: where nothing checked was collision-free, when the plan taken instead first meets a
        predicted object (later than ``time_s``); None where it is collision-free.
    """

    object_index: int
    category: str
    position: tuple[float, float]
    time_s: float
    replaced_by: str | None = None
    first_answer: str | None = None
    contact_s: float | None = None

    @property
    def changed(self) -> bool:
        return self.replaced_by is not None


@dataclass(frozen=True)
class ReflectionCounts:
    """Over some plans: how many record that self-reflection fired, how many it changed, and how many
    of those took a later contact, nothing being collision-free. Counts add up (``+``)."""

    fired: int = 0
    changed: int = 0
    later_contact: int = 0

    @classmethod
    def of(cls, plans: Iterable[Plan]) -> ReflectionCounts:
        reflections = [plan.reflection for plan in plans if plan.reflection is not None]
        return cls(
            fired=len(reflections),
            changed=sum(reflection.changed for reflection in reflections),
            later_contact=sum(reflection.contact_s is not None for reflection in reflections),
        )

    def __add__(self, other: ReflectionCounts) -> ReflectionCounts:
        return ReflectionCounts(
            self.fired + other.fired, self.changed + other.changed, self.later_contact + other.later_contact
        )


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
    reflection: what self-reflection did where the answer collided with a predicted object; None
        where it was off, the answer failed, or the answer was collision-free.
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
    reflection: Reflection | None = None

    @property
    def valid(self) -> bool:
        return self.trajectory is not None

    @property
    def transport_failed(self) -> bool:
        """The request for this frame failed before any answer (see ``TRANSPORT_FAILURE``)."""
        return self.trajectory is None and (self.failure or "").startswith(f"{TRANSPORT_FAILURE}:")
