"""Closed-loop metrics: what happened to the ego over one episode, and over many.

An episode is judged from its :class:`EgoTrace`, the ego's state at every simulation step, so the
metrics can be checked on hand-made traces. Units: metres, seconds, m/s, m/s^2, m/s^3. Positions
and headings are in highway-env's world frame; only differences of them are used.

Success follows DiLu: an episode succeeds when the ego collides with nothing for its whole
duration (leaving the road is reported separately, as off-road time).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

NEAR_MISS_TTC_S = 2.0


@dataclass(frozen=True)
class EgoTrace:
    """The ego at every simulation step of an episode, T steps, ``dt`` seconds apart.

    positions: (T, 2) world metres. speeds: (T,) m/s. headings: (T,) radians.
    lane_headings: (T,) radians, the direction of the lane under the ego (progress is measured
        along it, so weaving does not count as progress).
    crashed: (T,) bool. on_road: (T,) bool.
    ttc: (T,) seconds to collision with the vehicle ahead in the ego's lane; inf where there is
        none or the gap is opening.
    """

    dt: float
    positions: np.ndarray
    speeds: np.ndarray
    headings: np.ndarray
    lane_headings: np.ndarray
    crashed: np.ndarray
    on_road: np.ndarray
    ttc: np.ndarray

    def __len__(self) -> int:
        return len(self.speeds)

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {name: value for name, value in asdict(self).items() if name != "dt"}


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's outcome. None marks a value that does not exist (no vehicle ahead, too short)."""

    seed: int
    duration_s: float
    success: bool
    collided: bool
    collision_time_s: float | None
    progress_m: float
    mean_speed: float
    min_ttc_s: float | None
    mean_abs_jerk: float | None
    max_abs_jerk: float | None
    mean_abs_lateral_acceleration: float | None
    max_abs_lateral_acceleration: float | None
    off_road_s: float
    plans: int
    planner_failures: int
    mean_plan_latency_s: float | None
    p95_plan_latency_s: float | None = None  # None in episodes stored before it was recorded

    def to_json(self) -> dict:
        return asdict(self)


def ttc_to_leader(gap_m: float, ego_speed: float, leader_speed: float) -> float:
    """Seconds until the bumper-to-bumper ``gap_m`` closes at the current speeds; inf if it does not.

    A gap already closed (<= 0) is a collision now: 0 s.
    """
    if gap_m <= 0:
        return 0.0
    closing = ego_speed - leader_speed
    return gap_m / closing if closing > 0 else math.inf


def progress_along_lanes(positions: np.ndarray, lane_headings: np.ndarray) -> float:
    """Metres driven along the lanes: each step's displacement projected on the lane direction."""
    displacement = np.diff(positions, axis=0)  # (T-1, 2)
    direction = np.stack([np.cos(lane_headings[:-1]), np.sin(lane_headings[:-1])], axis=1)
    return float(np.einsum("ij,ij->", displacement, direction))


def longitudinal_jerk(speeds: np.ndarray, dt: float) -> np.ndarray:
    """(T-2,) m/s^3: the second finite difference of speed."""
    return np.diff(speeds, n=2) / dt**2


def lateral_acceleration(speeds: np.ndarray, headings: np.ndarray, dt: float) -> np.ndarray:
    """(T-1,) m/s^2: speed times yaw rate, the centripetal acceleration of the ego."""
    yaw_rate = np.diff(np.unwrap(headings)) / dt
    return 0.5 * (speeds[1:] + speeds[:-1]) * yaw_rate


def _mean_abs(values: np.ndarray) -> float | None:
    return float(np.mean(np.abs(values))) if values.size else None


def _max_abs(values: np.ndarray) -> float | None:
    return float(np.max(np.abs(values))) if values.size else None


def episode_metrics(
    trace: EgoTrace, seed: int, plans: int = 0, planner_failures: int = 0, plan_latencies: Sequence[float] = ()
) -> EpisodeMetrics:
    """Score one episode from its trace and planning counts."""
    crashed = np.asarray(trace.crashed, dtype=bool)
    collided = bool(crashed.any())
    jerk = longitudinal_jerk(trace.speeds, trace.dt)
    lateral = lateral_acceleration(trace.speeds, trace.headings, trace.dt)
    finite_ttc = trace.ttc[np.isfinite(trace.ttc)]
    return EpisodeMetrics(
        seed=seed,
        duration_s=float((len(trace) - 1) * trace.dt),
        success=not collided,
        collided=collided,
        collision_time_s=float(np.argmax(crashed) * trace.dt) if collided else None,
        progress_m=progress_along_lanes(trace.positions, trace.lane_headings),
        mean_speed=float(np.mean(trace.speeds)),
        min_ttc_s=float(finite_ttc.min()) if finite_ttc.size else None,
        mean_abs_jerk=_mean_abs(jerk),
        max_abs_jerk=_max_abs(jerk),
        mean_abs_lateral_acceleration=_mean_abs(lateral),
        max_abs_lateral_acceleration=_max_abs(lateral),
        # A state on step k stands for the interval up to step k+1.
        off_road_s=float(np.sum(~np.asarray(trace.on_road[:-1], dtype=bool)) * trace.dt),
        plans=plans,
        planner_failures=planner_failures,
        mean_plan_latency_s=float(np.mean(plan_latencies)) if len(plan_latencies) else None,
        p95_plan_latency_s=float(np.percentile(plan_latencies, 95)) if len(plan_latencies) else None,
    )


def _mean_of(values: Sequence[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def aggregate_metrics(episodes: Sequence[EpisodeMetrics]) -> dict:
    """Totals over episodes: the DiLu success rate and the means of every per-episode metric."""
    n = len(episodes)
    if n == 0:
        raise ValueError("no episodes to aggregate")
    plans = sum(e.plans for e in episodes)
    failures = sum(e.planner_failures for e in episodes)
    ttcs = [e.min_ttc_s for e in episodes if e.min_ttc_s is not None]
    return {
        "episodes": n,
        "success_rate": sum(e.success for e in episodes) / n,
        "collisions": sum(e.collided for e in episodes),
        "collision_rate": sum(e.collided for e in episodes) / n,
        "mean_progress_m": float(np.mean([e.progress_m for e in episodes])),
        "mean_speed": float(np.mean([e.mean_speed for e in episodes])),
        "mean_duration_s": float(np.mean([e.duration_s for e in episodes])),
        "mean_min_ttc_s": _mean_of(ttcs),
        "min_ttc_s": min(ttcs) if ttcs else None,
        # Near misses: a mean of minima is dominated by far, slowly closing leaders; this is not.
        "episodes_ttc_below_2s": sum(ttc < NEAR_MISS_TTC_S for ttc in ttcs),
        "mean_abs_jerk": _mean_of([e.mean_abs_jerk for e in episodes]),
        "max_abs_jerk": max((e.max_abs_jerk for e in episodes if e.max_abs_jerk is not None), default=None),
        "mean_abs_lateral_acceleration": _mean_of([e.mean_abs_lateral_acceleration for e in episodes]),
        "max_abs_lateral_acceleration": max(
            (e.max_abs_lateral_acceleration for e in episodes if e.max_abs_lateral_acceleration is not None),
            default=None,
        ),
        "total_off_road_s": float(sum(e.off_road_s for e in episodes)),
        "episodes_off_road": sum(e.off_road_s > 0 for e in episodes),
        "plans": plans,
        "planner_failures": failures,
        "planner_failure_rate": failures / plans if plans else 0.0,
        "mean_plan_latency_s": _mean_of([e.mean_plan_latency_s for e in episodes]),
        # Real time needs every episode within the replanning period: the worst episode's p95.
        "p95_plan_latency_s": max(
            (e.p95_plan_latency_s for e in episodes if e.p95_plan_latency_s is not None), default=None
        ),
    }
