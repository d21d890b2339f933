"""Self-reflection (Agent-Driver's): check a plan against what the planner may see, and re-plan.

The check: the ego box along the plan against the boxes of the objects' *predicted* futures in the
Observation (never the truth), with the evaluation's box geometry (:mod:`gptdriver.frames.collision`:
the same ego box, the exact box-vs-box test), counting the road users the collision metrics count
(vehicles and pedestrians, :data:`~gptdriver.frames.categories.ROAD_USERS`). A predicted box heads
where its prediction moves.

Where the plan collides, the planner takes the collision-free **candidate** nearest to it (mean
waypoint L2): what the decoder also wrote (the other likely meta actions' trajectories, samples),
the analytic ones here (constant velocity; the plan's own path braked at a few decelerations), and
any extra sources the planner was given (callables ``(observation) -> (6, 2) or None``). With none
collision-free the answer is kept. Chat models first get a second turn naming the object and the
time (:func:`follow_up_question`); see :class:`~gptdriver.planners.lm.planner.LanguageModelPlanner`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.categories import ROAD_USERS, short_name
from gptdriver.frames.collision import exact_contacts, predicted_object_steps
from gptdriver.frames.plan import Reflection
from gptdriver.frames.types import FUTURE_STEPS, FUTURE_TIMES, Observation
from gptdriver.language import formatting
from gptdriver.language.ego_motion import constant_velocity_rollout

# An extra candidate: a (6, 2) trajectory (ego frame, metres, 0.5 .. 3 s) for an observation, or None.
CandidateSource = Callable[[Observation], np.ndarray | None]
PROPOSAL_SOURCE = "proposal"  # the candidate source that is the prompt's learned proposal
# Braking candidates: the plan's path, never faster than braking from the current speed at these (m/s^2).
BRAKING_DECELERATIONS = (1.0, 2.0, 4.0, 8.0)


@dataclass(frozen=True)
class Hit:
    """The first collision of a trajectory with a predicted object.

    object_index: among the Observation's objects; step: the waypoint (0 .. 5);
    position: (2,) the object's predicted centre then, ego frame metres.
    """

    object_index: int
    category: str
    step: int
    position: np.ndarray

    @property
    def time_s(self) -> float:
        return float(FUTURE_TIMES[self.step])

    def reflection(self, replaced_by: str | None, first_answer: str | None = None) -> Reflection:
        return Reflection(
            object_index=self.object_index,
            category=self.category,
            position=(float(self.position[0]), float(self.position[1])),
            time_s=self.time_s,
            replaced_by=replaced_by,
            first_answer=first_answer,
        )


class PredictedCollisions:
    """The predicted road users of one Observation, ready to check trajectories against."""

    def __init__(self, observation: Observation):
        self.observation = observation
        self.objects = predicted_object_steps([observation], ROAD_USERS)

    def first_hit(self, trajectory: np.ndarray) -> Hit | None:
        """The earliest collision of a (6, 2) trajectory (ego frame, metres), None when it is collision-free."""
        rows = exact_contacts(np.asarray(trajectory, dtype=np.float64).reshape(FUTURE_STEPS, 2), self.objects)
        if rows.size == 0:
            return None
        first = rows[np.argmin(self.objects.waypoint[rows])]  # ties: the lowest row, the first object
        index = int(self.objects.obj[first])
        return Hit(
            object_index=index,
            category=self.observation.objects.categories[index],
            step=int(self.objects.waypoint[first]),
            position=self.objects.centre[first],
        )


def braked(trajectory: np.ndarray, speed_mps: float, deceleration: float) -> np.ndarray:
    """(6, 2) the path of ``trajectory`` (ego frame, metres) driven no farther at each step than
    braking from ``speed_mps`` at ``deceleration`` m/s^2 reaches: the same path, slower."""
    path = np.vstack([np.zeros((1, 2)), np.asarray(trajectory, dtype=np.float64)])  # (7, 2) from the origin
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])  # (7,) arc length
    stop_s = speed_mps / deceleration
    times = np.minimum(FUTURE_TIMES, stop_s)
    reach = np.minimum(along[1:], speed_mps * times - deceleration * times**2 / 2)
    return np.stack([np.interp(reach, along, path[:, 0]), np.interp(reach, along, path[:, 1])], axis=1)


def analytic_candidates(observation: Observation, trajectory: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Constant velocity, and the answer's path braked at each of :data:`BRAKING_DECELERATIONS`."""
    speed = float(np.hypot(*observation.ego.velocity))
    candidates = [("constant velocity", constant_velocity_rollout(observation.ego))]
    for deceleration in BRAKING_DECELERATIONS:
        candidates.append((f"braking {deceleration:g} m/s^2", braked(trajectory, speed, deceleration)))
    return candidates


def source_candidates(observation: Observation, sources: Mapping[str, CandidateSource]) -> list[tuple[str, np.ndarray]]:
    """What each extra source proposes for ``observation`` (a source may answer None)."""
    candidates = []
    for name, source in sources.items():
        proposal = source(observation)
        if proposal is None:
            continue
        proposal = np.asarray(proposal, dtype=np.float64)
        if proposal.shape != (FUTURE_STEPS, 2) or not np.all(np.isfinite(proposal)):
            raise GptDriverError(
                f"candidate source {name!r} gave frame {observation.token!r} a trajectory of shape "
                f"{proposal.shape}{'' if np.all(np.isfinite(proposal)) else ' with NaN or inf'}; expected finite (6, 2)"
            )
        candidates.append((name, proposal))
    return candidates


def nearest_clean(
    answer: np.ndarray, candidates: Sequence[tuple[str, np.ndarray]], check: PredictedCollisions
) -> tuple[str, np.ndarray] | None:
    """The collision-free candidate nearest to ``answer`` by mean waypoint L2 (the first of equals),
    None when every candidate collides."""
    best, best_distance = None, np.inf
    for label, trajectory in candidates:
        distance = float(np.linalg.norm(np.asarray(trajectory) - answer, axis=1).mean())
        if distance < best_distance and check.first_hit(trajectory) is None:
            best, best_distance = (label, trajectory), distance
    return best


def follow_up_question(observation: Observation, hit: Hit) -> str:
    """The second turn's user message for a chat model: the object, where it is now and where it is
    predicted at the collision, and when; asks for the whole answer again in the same format."""
    now = observation.objects.boxes[hit.object_index, :2]
    return (
        f"Self-reflection: your planned trajectory collides at {hit.time_s:g} s with the "
        f"{short_name(hit.category)} now at {formatting.point(now)}, predicted at "
        f"{formatting.point(hit.position)} then. Revise your plan to avoid it, and answer again in the same format."
    )
