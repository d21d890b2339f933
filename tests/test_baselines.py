"""Analytic baselines, features and the planner registry."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.roadmap import Lane, RoadMap
from gptdriver.frames.types import STEP_SECONDS, Observation
from gptdriver.planners.base import Planner
from gptdriver.planners.baselines import ConstantAccelerationPlanner, ConstantVelocityPlanner, LaneVelocityPlanner
from gptdriver.planners.features import EGO_FEATURES, OBJECT_FEATURES, ego_features, object_features
from gptdriver.planners.registry import (
    baseline_names,
    fit_baseline,
    load_planner,
    make_planner,
    planner_names,
    planner_spec,
)
from gptdriver.testing import make_frame
from gptdriver.testing.factory import straight_road_map

TIMES = STEP_SECONDS * np.arange(1, 7)


def with_ego(observation: Observation, **changes) -> Observation:
    return dataclasses.replace(observation, ego=dataclasses.replace(observation.ego, **changes))


# -- constant velocity ---------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [0.0, 3.0, 13.5])
def test_constant_velocity_reproduces_a_constant_speed_future(speed):
    frame = make_frame(speed=speed)
    (plan,) = ConstantVelocityPlanner().plan([frame.observation])
    assert plan.token == frame.token and plan.valid
    np.testing.assert_allclose(plan.trajectory, frame.truth.future, atol=1e-12)


def test_constant_velocity_follows_the_velocity_vector_not_just_its_forward_part():
    observation = with_ego(make_frame(speed=6.0).observation, velocity=np.array([-1.5, 6.0]))
    (plan,) = ConstantVelocityPlanner().plan([observation])
    np.testing.assert_allclose(plan.trajectory, np.column_stack([-1.5 * TIMES, 6.0 * TIMES]))


# -- constant acceleration -----------------------------------------------------------------------


@pytest.mark.parametrize(("speed", "acceleration"), [(8.0, 1.5), (12.0, -0.8), (0.0, 2.0), (5.0, 0.0)])
def test_constant_acceleration_reproduces_a_constant_acceleration_future(speed, acceleration):
    # -0.8 m/s^2 from 12 m/s does not stop within 3 s, so the future is the plain parabola.
    frame = make_frame(speed=speed, acceleration=acceleration)
    (plan,) = ConstantAccelerationPlanner().plan([frame.observation])
    np.testing.assert_allclose(plan.trajectory, frame.truth.future, atol=1e-9)


def test_constant_acceleration_stops_a_braking_ego_instead_of_reversing():
    speed, deceleration = 4.0, 3.0  # stops after 4/3 s, 8/3 m ahead
    frame = make_frame(speed=speed, acceleration=-deceleration)
    assert np.any(np.diff(frame.truth.future[:, 1]) < 0)  # the naive parabola would reverse
    (plan,) = ConstantAccelerationPlanner().plan([frame.observation])
    forward = plan.trajectory[:, 1]
    assert np.all(np.diff(forward) >= 0)
    np.testing.assert_allclose(forward[2:], speed**2 / (2 * deceleration))
    np.testing.assert_allclose(forward[:2], speed * TIMES[:2] - 0.5 * deceleration * TIMES[:2] ** 2)
    np.testing.assert_allclose(plan.trajectory[:, 0], 0.0, atol=1e-12)


def test_constant_acceleration_keeps_a_stopped_ego_still():
    (plan,) = ConstantAccelerationPlanner().plan([make_frame(speed=0.0).observation])
    np.testing.assert_allclose(plan.trajectory, 0.0, atol=1e-12)


def test_constant_acceleration_reads_the_history_not_the_reported_state():
    frame = make_frame(speed=9.0, acceleration=1.0)
    misleading = with_ego(frame.observation, velocity=np.zeros(2), acceleration=np.array([0.0, -5.0]))
    (plan,) = ConstantAccelerationPlanner().plan([misleading])
    np.testing.assert_allclose(plan.trajectory, frame.truth.future, atol=1e-9)


# -- shared planner behaviour --------------------------------------------------------------------


@pytest.mark.parametrize("planner_class", [ConstantVelocityPlanner, ConstantAccelerationPlanner])
def test_analytic_planners_plan_batches_in_order_and_ignore_the_ground_truth(planner_class):
    frames = [make_frame(token=f"t{i}", speed=2.0 + i, acceleration=0.3 * i) for i in range(4)]
    # Same observation, a different logged future: the plan must not change.
    other_truth = dataclasses.replace(frames[0].truth, future=frames[0].truth.future + 5.0)
    planner = planner_class()
    plans = planner.plan(Planner.observations(frames))
    assert [p.token for p in plans] == [f.token for f in frames]
    assert all(p.latency_s is not None and p.latency_s >= 0 for p in plans)
    assert all(p.trajectory.shape == (6, 2) for p in plans)
    assert planner.fit(frames) is planner
    again = planner.plan([dataclasses.replace(frames[0], truth=other_truth).observation])
    np.testing.assert_array_equal(again[0].trajectory, plans[0].trajectory)
    assert planner.plan([]) == []


# -- features ------------------------------------------------------------------------------------


def test_ego_features_carry_state_command_and_can_presence():
    frame = make_frame(speed=7.0, acceleration=0.5, command="LEFT")
    with_can = with_ego(frame.observation, can_speed=7.1, steering_curvature=0.01)
    plain, can = ego_features([frame.observation, with_can])
    assert plain.shape == can.shape == (EGO_FEATURES,)
    np.testing.assert_allclose(plain[:8], frame.ego.history[:4].ravel(), rtol=1e-6)
    np.testing.assert_allclose(plain[8:10], [0.0, 7.0])
    np.testing.assert_allclose(plain[13:17], [0.0, 0.0, 0.0, 0.0])  # no CAN bus: 0, absent
    np.testing.assert_allclose(can[13:17], [7.1, 1.0, 0.01, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(plain[-3:], [0.0, 1.0, 0.0])  # LEFT is index 1 (RIGHT, LEFT, FORWARD)


def test_object_features_sort_by_distance_mask_predictions_and_pad():
    predicted_far = np.full((6, 2), 99.0)
    frame = make_frame(
        objects=[
            {"xy": (0.0, 40.0), "predicted": predicted_far, "predicted_mask": [True] * 3 + [False] * 3},
            {"xy": (3.5, 5.0), "velocity": (0.0, 2.0), "category": "human.pedestrian.adult", "size": (0.6, 0.7)},
            {"xy": (-3.5, 20.0)},
        ]
    )
    features = object_features([frame.observation], k=4)[0]
    assert features.shape == (4, OBJECT_FEATURES)
    np.testing.assert_allclose(features[:3, 0:2], [[3.5, 5.0], [-3.5, 20.0], [0.0, 40.0]])
    np.testing.assert_allclose(features[0, 2:6], [0.0, 2.0, 0.6, 0.7])
    np.testing.assert_array_equal(features[0, 8:11], [0.0, 1.0, 0.0])  # pedestrian class
    far_predicted = features[2, 11:23].reshape(6, 2)
    np.testing.assert_allclose(far_predicted[:3], 99.0)
    np.testing.assert_allclose(far_predicted[3:], 0.0)  # masked steps are zeroed
    np.testing.assert_array_equal(features[2, 23:29], [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(features[:3, -1], 1.0)
    np.testing.assert_array_equal(features[3], 0.0)  # padding
    nearest_only = object_features([frame.observation], k=1)[0]
    np.testing.assert_array_equal(nearest_only[0], features[0])
    assert object_features([make_frame().observation], k=2).sum() == 0.0


def test_lane_velocity_follows_the_route_where_constant_velocity_runs_straight_on():
    # The route bends: 20 m straight ahead, then a lane heading 45 degrees to the right.
    bend = RoadMap(
        lanes=(
            Lane("a", np.array([[0.0, -10.0], [0.0, 20.0]]), 3.5, ("b",)),
            Lane("b", np.array([[0.0, 20.0], [50.0, 70.0]]), 3.5),
        ),
        route=("a", "b"),
    )
    frames = [
        make_frame(token="bend", speed=10.0, road_map=bend),
        make_frame(token="straight", speed=10.0, road_map=straight_road_map()),
    ]
    bent, straight = LaneVelocityPlanner().plan([f.observation for f in frames])
    np.testing.assert_allclose(
        straight.trajectory, ConstantVelocityPlanner().plan([frames[1].observation])[0].trajectory
    )
    # 30 m along the route: 20 m ahead, then 10 m along the 45 degree lane.
    np.testing.assert_allclose(bent.trajectory[-1], [10 / np.sqrt(2), 20 + 10 / np.sqrt(2)])
    np.testing.assert_allclose(np.linalg.norm(np.diff(bent.trajectory, axis=0), axis=1), 5.0)  # constant speed
    assert bent.valid and straight.failure is None


def test_lane_velocity_fails_frames_without_a_route_and_says_why():
    no_map, no_route = LaneVelocityPlanner().plan(
        [
            make_frame(token="a").observation,
            make_frame(token="b", road_map=RoadMap(lanes=straight_road_map().lanes)).observation,
        ]
    )
    assert (no_map.trajectory, no_map.failure) == (None, "no map")
    assert (no_route.trajectory, no_route.failure) == (None, "no route in the map")


# -- registry ------------------------------------------------------------------------------------


def test_registry_names_and_makes_every_baseline():
    assert baseline_names() == [
        "constant-velocity",
        "constant-acceleration",
        "lane-velocity",
        "ego-mlp",
        "object-mlp",
        "context-mlp",
        "memory",
    ]
    assert set(baseline_names()) <= set(planner_names())
    for name in baseline_names():
        planner = make_planner(name)
        assert isinstance(planner, Planner) and planner.name == name
        assert planner_spec(name).trainable == (name.endswith("-mlp") or name == "memory")
        assert planner_spec(name).epochs == name.endswith("-mlp")  # only the MLPs take seed and max_epochs


def test_registry_rejects_unknown_names_and_bad_settings():
    with pytest.raises(GptDriverError, match="unknown planner 'constant-jerk'.*constant-velocity"):
        make_planner("constant-jerk")
    with pytest.raises(GptDriverError, match="learning_rat"):
        make_planner("ego-mlp", learning_rat=0.1)
    with pytest.raises(GptDriverError, match="loss"):
        make_planner("object-mlp", loss="huber")
    with pytest.raises(GptDriverError, match="num_objects"):
        make_planner("ego-mlp", num_objects=4)
    with pytest.raises(GptDriverError, match="num_objects"):
        make_planner("object-mlp", num_objects=0)


def test_fit_baseline_returns_analytic_planners_untrained_and_needs_frames_for_learned_ones():
    assert fit_baseline("constant-velocity", []).name == "constant-velocity"
    with pytest.raises(GptDriverError, match="training split is empty"):
        fit_baseline("ego-mlp", [])


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: None, "no such model directory"),
        (lambda d: d.mkdir(), "no config.json"),
        (lambda d: (d.mkdir(), (d / "config.json").write_text("{not json")), "not valid JSON"),
        (lambda d: (d.mkdir(), (d / "config.json").write_text(json.dumps({"x": 1}))), "no 'planner' name"),
        (lambda d: (d.mkdir(), (d / "config.json").write_text(json.dumps({"planner": "nope"}))), "unknown planner"),
        (
            lambda d: (d.mkdir(), (d / "config.json").write_text(json.dumps({"planner": "constant-velocity"}))),
            "cannot be loaded",
        ),
    ],
)
def test_load_planner_explains_bad_directories(tmp_path, setup, message):
    directory = tmp_path / "model"
    setup(directory)
    with pytest.raises(GptDriverError, match=message):
        load_planner(directory)


def test_route_features_hold_the_rollout_and_the_nearest_lanes_or_constant_velocity():
    from gptdriver.planners.features import ROUTE_FEATURES, route_features

    mapped = make_frame(speed=8.0, road_map=straight_road_map(lanes=4, width=4.0, ego_lane=1)).observation
    features = route_features([mapped, make_frame().observation])
    assert features.shape == (2, ROUTE_FEATURES)
    np.testing.assert_allclose(features[0, :12].reshape(6, 2), np.column_stack([np.zeros(6), 8.0 * TIMES]))
    # Flag; nearest left lane at -4 m; nearest right at +4 m (not the one at +8 m).
    np.testing.assert_allclose(features[0, 12:], [1.0, -4.0, 1.0, 4.0, 1.0])
    # No map: the constant-velocity rollout (10 m/s) with the route flag off, no lanes.
    np.testing.assert_allclose(features[1, :12].reshape(6, 2), np.column_stack([np.zeros(6), 10.0 * TIMES]))
    np.testing.assert_array_equal(features[1, 12:], 0.0)
