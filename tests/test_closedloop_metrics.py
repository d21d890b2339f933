"""Closed-loop metrics on hand-made ego traces."""

import math

import numpy as np
import pytest

from gptdriver.closedloop.metrics import (
    EgoTrace,
    aggregate_metrics,
    episode_metrics,
    lateral_acceleration,
    longitudinal_jerk,
    progress_along_lanes,
    ttc_to_leader,
)


def straight_trace(speeds, dt=0.1, lane_heading=0.0, crashed_from=None, off_road=(), ttc=None):
    speeds = np.asarray(speeds, dtype=float)
    n = len(speeds)
    x = np.concatenate([[0.0], np.cumsum(speeds[:-1] * dt)])
    crashed = np.zeros(n, bool)
    if crashed_from is not None:
        crashed[crashed_from:] = True
    on_road = np.ones(n, bool)
    on_road[list(off_road)] = False
    return EgoTrace(
        dt=dt,
        positions=np.column_stack([x, np.zeros(n)]),
        speeds=speeds,
        headings=np.zeros(n),
        lane_headings=np.full(n, lane_heading),
        crashed=crashed,
        on_road=on_road,
        ttc=np.full(n, math.inf) if ttc is None else np.asarray(ttc, dtype=float),
    )


def test_constant_speed_has_no_jerk_and_progress_is_distance():
    trace = straight_trace(np.full(31, 20.0))
    metrics = episode_metrics(trace, seed=3)
    assert metrics.progress_m == pytest.approx(60.0)
    assert metrics.mean_speed == pytest.approx(20.0)
    assert metrics.mean_abs_jerk == pytest.approx(0.0)
    assert metrics.max_abs_lateral_acceleration == pytest.approx(0.0)
    assert metrics.duration_s == pytest.approx(3.0)
    assert metrics.success and not metrics.collided and metrics.collision_time_s is None
    assert metrics.min_ttc_s is None


def test_jerk_of_a_step_in_acceleration():
    dt = 0.1
    # Cruise, then accelerate at 2 m/s^2: the acceleration jumps once by 2 m/s^2 within one step.
    acceleration = np.r_[np.zeros(10), np.full(10, 2.0)]
    speeds = 10.0 + np.concatenate([[0.0], np.cumsum(acceleration * dt)])
    jerk = longitudinal_jerk(speeds, dt)
    assert np.max(np.abs(jerk)) == pytest.approx(2.0 / dt)
    assert np.count_nonzero(np.abs(jerk) > 1e-6) == 1


def test_lateral_acceleration_on_a_circle():
    dt, speed, radius = 0.1, 10.0, 50.0
    headings = speed / radius * dt * np.arange(20)  # turning at v / R rad/s
    lateral = lateral_acceleration(np.full(20, speed), headings, dt)
    assert lateral == pytest.approx(np.full(19, speed**2 / radius))
    # Heading wrap-around must not show as a huge yaw rate.
    wrapped = np.angle(np.exp(1j * (headings + np.pi - 0.5)))
    assert lateral_acceleration(np.full(20, speed), wrapped, dt) == pytest.approx(np.full(19, speed**2 / radius))


def test_progress_counts_along_the_lane_only():
    # Driving diagonally at 45 degrees to a lane along +x: only the x part is progress.
    positions = np.column_stack([np.arange(11.0), np.arange(11.0)])
    assert progress_along_lanes(positions, np.zeros(11)) == pytest.approx(10.0)
    # A lane heading the other way makes the same motion negative progress.
    assert progress_along_lanes(positions, np.full(11, np.pi)) == pytest.approx(-10.0)


def test_collision_fails_the_episode_and_records_its_time():
    metrics = episode_metrics(straight_trace(np.full(21, 15.0), crashed_from=12), seed=0)
    assert metrics.collided and not metrics.success
    assert metrics.collision_time_s == pytest.approx(1.2)


def test_off_road_time_and_min_ttc():
    ttc = np.full(21, math.inf)
    ttc[5], ttc[6] = 4.0, 2.5
    metrics = episode_metrics(straight_trace(np.full(21, 15.0), off_road=(3, 4, 5), ttc=ttc), seed=0)
    assert metrics.off_road_s == pytest.approx(0.3)
    assert metrics.min_ttc_s == pytest.approx(2.5)


def test_ttc_to_leader():
    assert ttc_to_leader(20.0, 25.0, 20.0) == pytest.approx(4.0)
    assert ttc_to_leader(20.0, 20.0, 25.0) == math.inf
    assert ttc_to_leader(-0.5, 20.0, 25.0) == 0.0


def test_aggregate_over_episodes():
    good = episode_metrics(straight_trace(np.full(11, 20.0)), seed=0, plans=2, plan_latencies=[0.1, 0.3])
    crashed = episode_metrics(straight_trace(np.full(11, 10.0), crashed_from=5), seed=1, plans=2, planner_failures=1)
    close_call = episode_metrics(straight_trace(np.full(11, 10.0), ttc=np.r_[np.full(10, np.inf), 1.5]), seed=2)
    assert aggregate_metrics([good, close_call])["episodes_ttc_below_2s"] == 1
    totals = aggregate_metrics([good, crashed])
    assert totals["episodes"] == 2
    assert totals["success_rate"] == pytest.approx(0.5)
    assert totals["collisions"] == 1
    assert totals["mean_progress_m"] == pytest.approx((20.0 + 10.0) / 2)
    assert totals["mean_speed"] == pytest.approx(15.0)
    assert totals["planner_failure_rate"] == pytest.approx(0.25)
    assert totals["mean_plan_latency_s"] == pytest.approx(0.2)
    assert good.p95_plan_latency_s == pytest.approx(0.29)  # numpy's linear percentile of 0.1 and 0.3
    slow = episode_metrics(straight_trace(np.full(11, 20.0)), seed=3, plans=2, plan_latencies=[0.1, 0.9])
    assert aggregate_metrics([good, slow, crashed])["p95_plan_latency_s"] == pytest.approx(0.86)  # the worst episode's
    assert crashed.p95_plan_latency_s is None
    with pytest.raises(ValueError):
        aggregate_metrics([])
