"""Analytic baselines: nothing to learn, and hard to beat in open loop.

AD-MLP and "Is Ego Status All You Need?" showed that the ego's own motion predicts most of its
next 3 s, so every comparison in gptdriver includes these. PDM (the nuPlan challenge's winner)
added the map: follow the route's lane centreline at a speed (``lane-velocity``). All waypoints are
(6, 2) in the ego frame at t (x right, y forward, metres) at 0.5 s .. 3 s.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from gptdriver.frames.plan import Plan
from gptdriver.frames.roadmap import route_rollout
from gptdriver.frames.types import FUTURE_TIMES, HISTORY_STEPS, STEP_SECONDS, Observation
from gptdriver.planners.base import Planner

HISTORY_TIMES = STEP_SECONDS * np.arange(-HISTORY_STEPS, 1)  # (5,) seconds, t-2 s .. t
# (3, 5) least-squares map from 5 positions to the coefficients of c0 + c1 t + c2 t^2.
_QUADRATIC_FIT = np.linalg.pinv(np.stack([np.ones_like(HISTORY_TIMES), HISTORY_TIMES, HISTORY_TIMES**2], axis=1))

# Below this speed (m/s) the direction of travel is unreliable; "backwards" then means against
# the ego's heading (-y).
_MIN_DIRECTION_SPEED = 0.1


def timed_plans(observations: Sequence[Observation], trajectories: np.ndarray, started: float) -> list[Plan]:
    """Plans from (N, 6, 2) trajectories, sharing the batch's wall time since ``started`` equally."""
    latency = (time.perf_counter() - started) / max(len(observations), 1)
    return [
        Plan(token=observation.token, trajectory=trajectory, latency_s=latency)
        for observation, trajectory in zip(observations, trajectories)
    ]


class ConstantVelocityPlanner(Planner):
    """Waypoints at the ego's current velocity vector: v * t for t = 0.5 .. 3 s."""

    name = "constant-velocity"

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        started = time.perf_counter()
        velocities = np.array([o.ego.velocity for o in observations]).reshape(-1, 2)  # (N, 2) m/s
        return timed_plans(observations, velocities[:, None, :] * FUTURE_TIMES[None, :, None], started)


class LaneVelocityPlanner(Planner):
    """Constant speed along the route's centreline (PDM's centreline idea, without its scoring):
    waypoints at arc lengths s0 + |v| t, where s0 is the ego's nearest point on its current lane.

    A frame whose observation has no map, or a map without a route (the ego on no known lane),
    fails with that reason; evaluation then scores it with the declared fallback (constant
    velocity) and counts it, so the two planners differ only where the map says something.
    """

    name = "lane-velocity"

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        started = time.perf_counter()
        rollouts = []
        for observation in observations:
            road_map = observation.road_map
            speed = float(np.hypot(*observation.ego.velocity))
            rollouts.append(None if road_map is None else route_rollout(road_map, speed, FUTURE_TIMES))
        latency = (time.perf_counter() - started) / max(len(observations), 1)
        return [
            Plan(token=o.token, trajectory=r, latency_s=latency)
            if r is not None
            else Plan(
                token=o.token,
                trajectory=None,
                failure="no map" if o.road_map is None else "no route in the map",
                latency_s=latency,
            )
            for o, r in zip(observations, rollouts)
        ]


class ConstantAccelerationPlanner(Planner):
    """Velocity and acceleration from the ego's history, extrapolated; a braking ego stops.

    Both come from a least-squares quadratic through the five history positions (t-2 s .. t), a
    Savitzky-Golay finite-difference stencil: exact for a constant acceleration, and on recorded
    NGSIM driving closer to the human future than the 3-point backward difference, whose second
    difference amplifies position noise. Reading the history rather than ``ego.velocity`` /
    ``ego.acceleration`` keeps the planner independent of how a source fills those. Once the
    velocity would turn against the current direction of travel the ego holds its position instead
    of driving backwards.
    """

    name = "constant-acceleration"

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        started = time.perf_counter()
        histories = np.array([o.ego.history for o in observations]).reshape(-1, HISTORY_STEPS + 1, 2)
        return timed_plans(observations, quadratic_fit_futures(histories), started)


def quadratic_fit_futures(histories: np.ndarray) -> np.ndarray:
    """(N, 6, 2) extrapolated futures from (N, 5, 2) ego histories (ego frame, last row (0, 0)): a
    quadratic fitted to the history, continued until the ego would reverse (the ``constant-acceleration``
    baseline)."""
    # p(t) = c0 + c1 t + c2 t^2 fitted to each coordinate: c1 is the velocity at t = 0, 2 c2 the
    # acceleration. The plan starts from the ego's recorded position, not the fitted c0.
    coefficients = np.einsum("ck,nkd->ncd", _QUADRATIC_FIT, histories)  # (N, 3, 2)
    position, velocity, acceleration = histories[:, -1], coefficients[:, 1], 2 * coefficients[:, 2]
    speed = np.linalg.norm(velocity, axis=1, keepdims=True)
    forward = np.array([0.0, 1.0])
    direction = np.where(speed > _MIN_DIRECTION_SPEED, velocity / np.maximum(speed, 1e-12), forward)
    along_velocity = np.sum(velocity * direction, axis=1)  # (N,)
    along_acceleration = np.sum(acceleration * direction, axis=1)
    # The along-track speed v + a t reaches 0 at t = -v / a when decelerating; freeze time there.
    decelerating = along_acceleration < 0
    stop_time = np.full(len(histories), np.inf)
    stop_time[decelerating] = np.maximum(along_velocity[decelerating], 0.0) / -along_acceleration[decelerating]
    times = np.minimum(FUTURE_TIMES[None, :], stop_time[:, None])[:, :, None]  # (N, 6, 1)
    return position[:, None, :] + velocity[:, None, :] * times + 0.5 * acceleration[:, None, :] * times**2
