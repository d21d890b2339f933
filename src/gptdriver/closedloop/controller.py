"""Track a planned trajectory: pure pursuit for steering, PID for speed.

The planner speaks waypoints; highway-env's ``ContinuousAction`` speaks acceleration and steering.
:class:`PlanTracker` sits between them, called at the simulation frequency between replans.

Everything here is in highway-env's world frame (x along the road, y *down*, headings from +x
towards +y). That frame is a plain right-handed frame for the kinematics (position += v (cos h,
sin h) dt, heading += v sin(beta) / (L / 2) dt), so the usual pure-pursuit formulas hold unchanged;
only the picture is mirrored. :func:`plan_to_world` maps a plan out of the ego frame (x right, y
forward, y-up convention) into it.

highway-env's kinematic bicycle is referenced at the vehicle centre with wheelbase = length: the
slip angle is beta = atan(tan(delta) / 2) and the centre's path curvature is 2 sin(beta) / L. The
controller inverts exactly that relation, so a commanded curvature is the curvature driven.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gptdriver.frames.types import STEP_SECONDS

# Below this length (m) a plan does not say where to go; the tracker then holds the heading.
_DEGENERATE_PATH_M = 0.05


@dataclass(frozen=True)
class TrackedPlan:
    """A plan in highway-env's world frame, ready to track.

    points: (K + 1, 2) world positions, metres: the ego position at plan time, then the waypoints.
    times: (K + 1,) seconds since plan time (0, 0.5, ..., 3 for a 6-waypoint plan).
    """

    points: np.ndarray
    times: np.ndarray

    def __post_init__(self):
        if self.points.ndim != 2 or self.points.shape[1] != 2 or len(self.points) != len(self.times):
            raise ValueError(f"points {self.points.shape} and times {self.times.shape} do not match")

    @property
    def segment_speeds(self) -> np.ndarray:
        """(K,) m/s: the mean speed the plan asks for on each segment."""
        return np.linalg.norm(np.diff(self.points, axis=0), axis=1) / np.diff(self.times)

    def target_speed(self, elapsed: float) -> float:
        """The planned speed ``elapsed`` seconds after plan time.

        Segment mean speeds are taken at segment mid-times and interpolated linearly (held
        constant before the first and after the last), so the profile is continuous.
        """
        mid_times = 0.5 * (self.times[:-1] + self.times[1:])
        return float(np.interp(elapsed, mid_times, self.segment_speeds))

    def target_acceleration(self, elapsed: float) -> float:
        """The slope of :meth:`target_speed` at ``elapsed`` (m/s^2), used as feed-forward."""
        mid_times = 0.5 * (self.times[:-1] + self.times[1:])
        if len(mid_times) < 2 or elapsed < mid_times[0] or elapsed > mid_times[-1]:
            return 0.0
        slopes = np.diff(self.segment_speeds) / np.diff(mid_times)
        index = min(int(np.searchsorted(mid_times, elapsed, side="right")) - 1, len(slopes) - 1)
        return float(slopes[max(index, 0)])


def ego_to_world(points: np.ndarray, ego_position: np.ndarray, ego_heading: float) -> np.ndarray:
    """Map points (K, 2), ego frame (x right, y forward), into highway-env's world frame (K, 2).

    ego_position: (2,) world position; ego_heading: world heading (radians, from +x towards +y).
    Because highway-env's y axis points down, the ego's right is (-sin h, cos h).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    forward = np.array([np.cos(ego_heading), np.sin(ego_heading)])
    right = np.array([-np.sin(ego_heading), np.cos(ego_heading)])
    return np.asarray(ego_position, dtype=np.float64) + points[:, :1] * right + points[:, 1:] * forward


def plan_to_world(
    trajectory: np.ndarray, ego_position: np.ndarray, ego_heading: float, step_seconds: float = STEP_SECONDS
) -> TrackedPlan:
    """Map a plan (K, 2), ego frame (x right, y forward), into highway-env's world frame (see
    :func:`ego_to_world`), the ego position at plan time first."""
    world = ego_to_world(trajectory, ego_position, ego_heading)
    points = np.vstack([np.asarray(ego_position, dtype=np.float64)[None, :], world])
    return TrackedPlan(points=points, times=step_seconds * np.arange(len(points)))


def lookahead_point(path: np.ndarray, position: np.ndarray, distance: float) -> np.ndarray | None:
    """The point ``distance`` metres along ``path`` (M, 2) beyond the vehicle's projection on it.

    Past the end of the path the last segment is extended in a straight line. None when the path
    has (almost) no length, i.e. the plan says "stand still".
    """
    segments = np.diff(path, axis=0)  # (M-1, 2)
    lengths = np.linalg.norm(segments, axis=1)
    keep = lengths > 1e-9
    if lengths.sum() < _DEGENERATE_PATH_M:
        return None
    starts, segments, lengths = path[:-1][keep], segments[keep], lengths[keep]
    # Project the vehicle on every segment at once; the nearest projection gives its arc length.
    fraction = np.clip(np.einsum("ij,ij->i", position - starts, segments) / lengths**2, 0.0, 1.0)
    nearest = starts + fraction[:, None] * segments
    closest = int(np.argmin(np.linalg.norm(nearest - position, axis=1)))
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    target_s = cumulative[closest] + fraction[closest] * lengths[closest] + distance
    index = min(int(np.searchsorted(cumulative, target_s, side="right")) - 1, len(lengths) - 1)
    along = (target_s - cumulative[index]) / lengths[index]  # > 1 on the extended last segment
    return starts[index] + along * segments[index]


@dataclass
class PlanTracker:
    """Pure pursuit on the planned path plus PID on the planned speed profile.

    lookahead_time_s, min_lookahead_m, max_lookahead_m: the pure-pursuit look-ahead is
        speed * lookahead_time_s, clipped to [min, max] metres.
    kp, ki, kd: PID gains on the speed error (1/s, 1/s^2, dimensionless).
    speed_preview_s: track the planned speed this far ahead, to make up for the response lag.
    vehicle_length: metres; highway-env's kinematic wheelbase (its LENGTH).
    acceleration_range, steering_range: the ContinuousAction ranges (m/s^2, rad) the commands are
        clipped to and normalised by.
    """

    lookahead_time_s: float = 0.6
    min_lookahead_m: float = 5.0
    max_lookahead_m: float = 25.0
    kp: float = 2.0
    ki: float = 0.2
    kd: float = 0.05
    integral_limit: float = 5.0
    speed_preview_s: float = 0.1
    vehicle_length: float = 5.0
    acceleration_range: tuple[float, float] = (-5.0, 5.0)
    steering_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)
    _integral: float = field(default=0.0, init=False, repr=False)
    _previous_error: float | None = field(default=None, init=False, repr=False)
    _previous_steering: float = field(default=0.0, init=False, repr=False)

    def reset(self, steering: float = 0.0) -> None:
        """Forget the PID state; ``steering`` (rad) is the wheel angle the vehicle has now."""
        self._integral, self._previous_error, self._previous_steering = 0.0, None, float(steering)

    def control(
        self, plan: TrackedPlan, elapsed: float, position: np.ndarray, heading: float, speed: float, dt: float
    ) -> tuple[float, float]:
        """(acceleration m/s^2, steering rad) for the vehicle's state, ``elapsed`` s into ``plan``."""
        return self._speed_command(plan, elapsed, speed, dt), self._steering_command(plan, position, heading, speed)

    def normalised(self, acceleration: float, steering: float) -> np.ndarray:
        """The commands as ContinuousAction's [-1, 1] action vector [throttle, steering]."""
        low_a, high_a = self.acceleration_range
        low_s, high_s = self.steering_range
        return np.clip(
            np.array(
                [2 * (acceleration - low_a) / (high_a - low_a) - 1, 2 * (steering - low_s) / (high_s - low_s) - 1]
            ),
            -1.0,
            1.0,
        )

    def _speed_command(self, plan: TrackedPlan, elapsed: float, speed: float, dt: float) -> float:
        preview = elapsed + self.speed_preview_s
        error = plan.target_speed(preview) - speed
        self._integral = float(np.clip(self._integral + error * dt, -self.integral_limit, self.integral_limit))
        derivative = 0.0 if self._previous_error is None else (error - self._previous_error) / dt
        self._previous_error = error
        command = plan.target_acceleration(preview) + self.kp * error + self.ki * self._integral + self.kd * derivative
        return float(np.clip(command, *self.acceleration_range))

    def _steering_command(self, plan: TrackedPlan, position: np.ndarray, heading: float, speed: float) -> float:
        distance = float(np.clip(self.lookahead_time_s * abs(speed), self.min_lookahead_m, self.max_lookahead_m))
        target = lookahead_point(plan.points, np.asarray(position, dtype=np.float64), distance)
        if target is None:
            steering = 0.0
        else:
            # Measure the angle from the centre's direction of travel (heading + slip).
            slip = np.arctan(0.5 * np.tan(self._previous_steering))
            offset = target - position
            alpha = np.arctan2(offset[1], offset[0]) - (heading + slip)
            curvature = 2.0 * np.sin(alpha) / max(float(np.hypot(*offset)), 1e-6)
            sin_slip = np.clip(curvature * self.vehicle_length / 2.0, -0.99, 0.99)
            steering = float(np.arctan(2.0 * np.tan(np.arcsin(sin_slip))))
        self._previous_steering = float(np.clip(steering, *self.steering_range))
        return self._previous_steering
