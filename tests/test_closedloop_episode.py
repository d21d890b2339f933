"""Closed-loop episodes in highway-env: conventions end to end, collisions, fallbacks, determinism."""

from dataclasses import replace

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from gptdriver.closedloop.episode import EpisodeConfig, run_episode
from gptdriver.frames.geometry import world_to_ego, y_down_to_y_up
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_STEPS, STEP_SECONDS
from gptdriver.planners.base import Planner

TIMES = STEP_SECONDS * np.arange(1, FUTURE_STEPS + 1)
FEW_CARS = EpisodeConfig(env="highway", duration_s=4.0, lanes=3, vehicles=4)


class FixedPlanner(Planner):
    """Plans the same ego-frame trajectory every time, from ``trajectory(observation)``."""

    name = "fixed"

    def __init__(self, trajectory):
        self.trajectory = trajectory

    def plan(self, observations):
        return [Plan(token=o.token, trajectory=self.trajectory(o)) for o in observations]


def straight_at(speed):
    return FixedPlanner(lambda o: np.column_stack([np.zeros(FUTURE_STEPS), speed * TIMES]))


def clear_road(env, ego):
    env.road.vehicles[:] = [ego]


def park_car_ahead(distance_m):
    def edit(env, ego):
        clear_road(env, ego)
        lane = ego.lane
        s, _ = lane.local_coordinates(ego.position)
        env.road.vehicles.append(
            Vehicle(env.road, lane.position(s + distance_m, 0.0), lane.heading_at(s + distance_m), 0.0)
        )

    return edit


def test_a_plan_to_the_right_moves_the_ego_to_its_right():
    # Ego frame: x is the driver's right. highway-env's y axis points down, so its right is +y.
    drift_right = FixedPlanner(lambda o: np.column_stack([1.0 * TIMES, o.ego.velocity[1] * TIMES]))
    result = run_episode(FEW_CARS, drift_right, seed=3, edit_scene=clear_road)
    egos = [record["ego"] for record in result.steps]
    # Each plan drifts right of the ego's current heading, so the ego turns ever further right.
    assert egos[-1]["y"] - egos[0]["y"] > 3.0
    assert all(later["heading"] > earlier["heading"] for earlier, later in zip(egos[1:], egos[2:]))
    assert egos[-1]["x"] > egos[0]["x"] + 50
    assert result.metrics.planner_failures == 0 and result.metrics.plans == 8


def test_tracks_the_centre_of_the_next_lane_in_highway_env():
    staged = {}

    def stage(env, ego):
        clear_road(env, ego)
        staged["ego"] = ego
        _from, _to, lane_id = ego.lane_index
        staged["lane"] = env.road.network.get_lane((_from, _to, 1 - min(lane_id, 1)))  # a neighbour lane

    def next_lane_at_22(observation):
        ego, lane = staged["ego"], staged["lane"]
        s, _ = lane.local_coordinates(ego.position)
        world = np.array([lane.position(s + 22.0 * t, 0.0) for t in TIMES])
        points, heading = y_down_to_y_up(world, ego.heading)
        return world_to_ego(points, y_down_to_y_up(ego.position), float(heading))

    result = run_episode(
        EpisodeConfig(env="highway", duration_s=8.0, lanes=2, vehicles=2),
        FixedPlanner(next_lane_at_22),
        5,
        edit_scene=stage,
    )
    ego, lane = staged["ego"], staged["lane"]
    _, lateral = lane.local_coordinates(ego.position)
    assert abs(lateral) < 0.15
    assert ego.speed == pytest.approx(22.0, abs=0.5)
    assert result.metrics.success and result.metrics.off_road_s == 0.0


def test_driving_straight_at_speed_into_a_stopped_car_collides_and_is_counted():
    settings = EpisodeConfig(env="highway", duration_s=10.0, lanes=1, vehicles=2)  # one lane: no way round
    result = run_episode(settings, straight_at(25.0), seed=1, edit_scene=park_car_ahead(150.0))
    assert result.ended == "collision"
    assert result.metrics.collided and not result.metrics.success
    assert 0.0 < result.metrics.collision_time_s < 10.0
    assert result.metrics.min_ttc_s is not None and result.metrics.min_ttc_s < 1.0
    # The IDM driver brakes behind the same car.
    expert = run_episode(settings, None, seed=1, edit_scene=park_car_ahead(150.0))
    assert expert.metrics.success and expert.ended == "duration"


def test_the_idm_expert_succeeds_on_an_easy_seed():
    result = run_episode(EpisodeConfig(env="highway", duration_s=10.0, lanes=4, vehicles=8), None, seed=0)
    assert result.metrics.success and result.ended == "duration"
    assert result.metrics.progress_m > 150.0
    assert result.metrics.duration_s == pytest.approx(10.0)
    assert result.metrics.plans == 0 and all(record["plan"] is None for record in result.steps)


class BrokenPlanner(Planner):
    name = "broken"

    def __init__(self):
        self.calls = 0

    def plan(self, observations):
        self.calls += 1
        if self.calls % 2:
            return [Plan(token=o.token, trajectory=None, failure="no answer") for o in observations]
        return [Plan(token=o.token, trajectory=np.full((FUTURE_STEPS, 2), np.nan)) for o in observations]


def test_failed_plans_fall_back_to_constant_velocity_and_are_counted():
    result = run_episode(FEW_CARS, BrokenPlanner(), seed=2, edit_scene=clear_road)
    assert result.metrics.plans == 8
    assert result.metrics.planner_failures == 8
    assert all(record["fallback"] for record in result.steps)
    assert result.steps[0]["failure"] == "no answer"
    assert "unusable trajectory" in result.steps[1]["failure"]
    first = result.steps[0]
    speed = first["ego"]["speed"]
    assert first["plan"][-1] == pytest.approx([0.0, speed * 3.0], abs=1e-3)  # v * 3 s straight ahead
    assert result.metrics.success


def test_episodes_are_deterministic_by_seed():
    planner = FixedPlanner(lambda o: np.column_stack([0.2 * TIMES, o.ego.velocity[1] * TIMES]))
    first = run_episode(FEW_CARS, planner, seed=7)
    again = run_episode(FEW_CARS, planner, seed=7)
    other = run_episode(FEW_CARS, planner, seed=8)
    timing = {"mean_plan_latency_s": None, "p95_plan_latency_s": None}  # wall time, the one thing that may differ
    assert replace(first.metrics, **timing) == replace(again.metrics, **timing)
    assert [r["ego"] for r in first.steps] == [r["ego"] for r in again.steps]
    assert [r["ego"] for r in first.steps] != [r["ego"] for r in other.steps]


def test_route_steering_keeps_a_drifting_plan_in_its_lane_and_says_so():
    staged = {}

    def stage(env, ego):
        clear_road(env, ego)
        staged["ego"] = ego

    def lateral_offset():
        ego = staged["ego"]
        return ego.lane.local_coordinates(ego.position)[1]

    drifting = FixedPlanner(lambda o: np.column_stack([0.3 * TIMES, o.ego.velocity[1] * TIMES]))  # 0.9 m in 3 s
    settings = EpisodeConfig(env="highway", duration_s=6.0, lanes=3, vehicles=2)
    plain = run_episode(settings, drifting, seed=4, edit_scene=stage)
    drifted = lateral_offset()
    steered = run_episode(replace(settings, route_steering=True), drifting, seed=4, edit_scene=stage)
    assert abs(lateral_offset()) < 0.3 < drifted
    assert all(record["route_followed"] for record in steered.steps)
    assert "route_followed" not in plain.steps[0]
    assert (
        "route_steering" not in settings.to_json()
        and replace(settings, route_steering=True).to_json()["route_steering"]
    )
