"""Self-reflection (Agent-Driver's): check a plan against what the planner may see, and re-plan.

The check: the ego box along the plan against the boxes of the objects' *predicted* futures
(never the truth), with the evaluation's box geometry (:mod:`gptdriver.frames.collision`: the ego
box, grown by a margin on every side, by default :data:`DEFAULT_EGO_MARGIN_M`, and the exact
box-vs-box test), counting the road
users the collision metrics count (vehicles and pedestrians,
:data:`~gptdriver.frames.categories.ROAD_USERS`), every 0.1 s: at the waypoints and on the straight
lines between them (:data:`SUBSTEPS`). The predictions are the Observation's own and, with ``lanes``
where it has a map, each object's lane-following paths as well (:mod:`gptdriver.frames.lane_prediction`:
on along its lane at its speed, into every branch; off by default, since at a junction a car's paths
fan out three ways and leave no plan clear, docs/results.md). A predicted box heads where its
prediction moves. A plan must also
leave room to stop: after its last waypoint the ego brakes along its last heading at
:data:`STOPPING_DECELERATION` for 3 s more, and so does each object from its last predicted velocity
(a car ahead may brake as hard as the ego), and a contact then counts too.

Where the plan collides, the planner takes the collision-free **candidate** nearest to it (mean
waypoint L2): what the decoder also wrote (the other likely meta actions' trajectories, samples),
the analytic ones here (constant velocity; the plan's own path braked at a few decelerations), and
any extra sources the planner was given (callables ``(observation) -> (6, 2) or None``). With none
collision-free, it takes the candidate whose first contact comes latest, if any is later than the
answer's: braking hardest often meets a car that will not stop, but later, and the next replanning
(0.5 s on) has more room. Otherwise the answer is kept. Chat models first get a second turn naming the object and the
time (:func:`follow_up_question`); see :class:`~gptdriver.planners.lm.planner.LanguageModelPlanner`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.categories import ROAD_USERS, short_name
from gptdriver.frames.collision import (
    ObjectSteps,
    braked_continuation,
    braking_reach,
    continued_futures,
    exact_contacts,
    futures_object_steps,
    interpolated_futures,
    interpolated_steps,
    predicted_futures,
)
from gptdriver.frames.lane_prediction import lane_following_paths, objects_with_paths
from gptdriver.frames.plan import Reflection
from gptdriver.frames.types import FUTURE_STEPS, STEP_SECONDS, Observation
from gptdriver.language import formatting
from gptdriver.language.ego_motion import constant_velocity_rollout

# An extra candidate: a (6, 2) trajectory (ego frame, metres, 0.5 .. 3 s) for an observation, or None.
CandidateSource = Callable[[Observation], np.ndarray | None]
PROPOSAL_SOURCE = "proposal"  # the candidate source that is the prompt's learned proposal
# Braking candidates: the plan's path, never faster than braking from the current speed at these (m/s^2).
BRAKING_DECELERATIONS = (1.0, 2.0, 4.0, 8.0)
# A plan leaves room to stop when braking at this rate (m/s^2) after its last waypoint, with every
# object braking as hard, meets no predicted object. Without it, a plan that closed on a slower car
# at highway speed passed the 3 s check at every replanning with a gentle brake, until no brake could
# stop it (docs/results.md).
STOPPING_DECELERATION = 4.0
# The check looks at every 1/SUBSTEPS of a step (0.1 s), the ego and the objects moving linearly
# between their waypoints. At 0.5 s alone a car crossing at 8 m/s moves 4 m between two looks, twice
# its width, and the ego entering an intersection passed through it unseen (docs/results.md).
SUBSTEPS = 5
# By default the ego's box grows by this on every side in the check (m). The evaluation's box is
# nuScenes' ego, 4.08 x 1.85 m, smaller than highway-env's cars (5 x 2 m), and a plan that passes a
# predicted box by centimetres meets the real car, which also strays from its prediction.
DEFAULT_EGO_MARGIN_M = 0.5


@dataclass(frozen=True)
class Hit:
    """The first collision of a trajectory with a predicted object.

    object_index: among the Observation's objects; time_s: seconds from now, past 3 s while the ego
    brakes to stop after the plan's last waypoint (:data:`STOPPING_DECELERATION`); position: (2,) the
    object's predicted centre then, ego frame metres.
    """

    object_index: int
    category: str
    time_s: float
    position: np.ndarray

    @property
    def while_stopping(self) -> bool:
        """The hit comes after the plan's last waypoint, while the ego brakes to stop."""
        return self.time_s > FUTURE_STEPS * STEP_SECONDS

    def reflection(
        self, replaced_by: str | None, first_answer: str | None = None, contact_s: float | None = None
    ) -> Reflection:
        return Reflection(
            object_index=self.object_index,
            category=self.category,
            position=(float(self.position[0]), float(self.position[1])),
            time_s=self.time_s,
            replaced_by=replaced_by,
            first_answer=first_answer,
            contact_s=contact_s,
        )


class PredictedCollisions:
    """The predicted road users of one Observation (their own predictions and, with ``lanes``, their
    lane-following paths), ready to check trajectories against, every 1/:data:`SUBSTEPS` of a step
    over the plan's 3 s and its stopping tail's 3 s more. margin_m: metres the ego's box grows on
    every side."""

    def __init__(self, observation: Observation, margin_m: float = DEFAULT_EGO_MARGIN_M, lanes: bool = False):
        self.observation = observation
        self.margin_m = margin_m
        paths = lane_following_paths(observation.objects, observation.road_map if lanes else None)
        objects = objects_with_paths(observation.objects, paths)
        self.owner = np.concatenate([np.arange(len(observation.objects)), paths.obj])  # row -> object index
        futures = predicted_futures(objects)
        self.objects = futures_object_steps(
            objects, interpolated_futures(objects.boxes[:, :2], futures, SUBSTEPS), ROAD_USERS
        )
        self.continued = futures_object_steps(
            objects,
            interpolated_futures(futures.centre[:, -1], continued_futures(futures, STOPPING_DECELERATION), SUBSTEPS),
            ROAD_USERS,
        )

    def first_hit(self, trajectory: np.ndarray) -> Hit | None:
        """The earliest collision of a (6, 2) trajectory (ego frame, metres), then of its stopping
        tail; None when both are collision-free."""
        trajectory = np.asarray(trajectory, dtype=np.float64).reshape(FUTURE_STEPS, 2)
        path = interpolated_steps(np.zeros((1, 2)), trajectory[None], SUBSTEPS)[0]
        hit = self._first(exact_contacts(path, self.objects, self.margin_m), self.objects, start_s=0.0)
        if hit is None:
            tail = stopping_tail(trajectory, STOPPING_DECELERATION)
            path = interpolated_steps(trajectory[-1:], tail[None], SUBSTEPS)[0]
            hit = self._first(
                exact_contacts(path, self.continued, self.margin_m), self.continued, start_s=FUTURE_STEPS * STEP_SECONDS
            )
        return hit

    def _first(self, rows: np.ndarray, objects: ObjectSteps, start_s: float) -> Hit | None:
        if rows.size == 0:
            return None
        first = rows[np.argmin(objects.waypoint[rows])]  # ties: the lowest row, the first object
        index = int(self.owner[objects.obj[first]])
        return Hit(
            object_index=index,
            category=self.observation.objects.categories[index],
            time_s=round(start_s + STEP_SECONDS * (int(objects.waypoint[first]) + 1) / SUBSTEPS, 6),
            position=objects.centre[first],
        )


def stopping_tail(trajectory: np.ndarray, deceleration: float) -> np.ndarray:
    """(6, 2) where the ego is at 0.5 .. 3 s after the last waypoint of ``trajectory`` (6, 2, ego
    frame, metres) braking at ``deceleration`` m/s^2, as an object's prediction is continued."""
    return braked_continuation(trajectory[None], deceleration)[0]


def braked(trajectory: np.ndarray, speed_mps: float, deceleration: float) -> np.ndarray:
    """(6, 2) the path of ``trajectory`` (ego frame, metres) driven no farther at each step than
    braking from ``speed_mps`` at ``deceleration`` m/s^2 reaches: the same path, slower."""
    path = np.vstack([np.zeros((1, 2)), np.asarray(trajectory, dtype=np.float64)])  # (7, 2) from the origin
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])  # (7,) arc length
    reach = np.minimum(along[1:], braking_reach(speed_mps, deceleration))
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


@dataclass(frozen=True)
class Choice:
    """The candidate a colliding answer gives way to: its label, its (6, 2) trajectory (ego frame,
    metres), and its own first hit (None: collision-free)."""

    label: str
    trajectory: np.ndarray
    hit: Hit | None


def safest_candidate(
    answer: np.ndarray, answer_hit: Hit, candidates: Sequence[tuple[str, np.ndarray]], check: PredictedCollisions
) -> Choice | None:
    """The collision-free candidate nearest to ``answer`` by mean waypoint L2 (the first of equals).
    Where every candidate collides, the one whose first hit comes latest, later than the answer's
    (the nearest of equals): the next replanning finds more room. None when no candidate does better
    than the answer."""
    clean, clean_distance = None, np.inf
    latest, latest_key = None, (answer_hit.time_s, -np.inf)
    for label, trajectory in candidates:
        distance = float(np.linalg.norm(np.asarray(trajectory) - answer, axis=1).mean())
        if distance >= clean_distance:
            continue  # a clean candidate is nearer: this one is of no use
        hit = check.first_hit(trajectory)
        if hit is None:
            clean, clean_distance = Choice(label, trajectory, None), distance
        elif hit.time_s > answer_hit.time_s and (hit.time_s, -distance) > latest_key:
            latest, latest_key = Choice(label, trajectory, hit), (hit.time_s, -distance)
    return clean or latest


def follow_up_question(observation: Observation, hit: Hit) -> str:
    """The second turn's user message for a chat model: the object, where it is now and where it is
    predicted at the collision, and when; asks for the whole answer again in the same format."""
    now = observation.objects.boxes[hit.object_index, :2]
    collides = (
        f"leaves no room to stop: braking at {STOPPING_DECELERATION:g} m/s^2 after its last waypoint, it meets"
        if hit.while_stopping
        else "collides"
    )
    return (
        f"Self-reflection: your planned trajectory {collides} at {hit.time_s:g} s with the "
        f"{short_name(hit.category)} now at {formatting.point(now)}, predicted at "
        f"{formatting.point(hit.position)} then. Revise your plan to avoid it, and answer again in the same format."
    )
