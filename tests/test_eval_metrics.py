"""L2 and collision on hand-built frames whose answers are worked out by hand, per convention."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gptdriver.evaluation.collision import trajectory_collisions
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.evaluation.metrics import Convention, collision_by_horizon, l2_by_horizon
from gptdriver.evaluation.occupancy import EGO_FORWARD_OFFSET_M, EGO_LENGTH_M
from gptdriver.frames.collision import object_steps
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Frame
from gptdriver.testing import make_frame

# The human swerves into the left lane (x = -4 m), clear of anything in the ego lane.
SWERVE = np.array([[-0.5, 5.0], [-1.5, 10.0], [-3.0, 15.0], [-4.0, 20.0], [-4.0, 25.0], [-4.0, 30.0]])
# The plan drives on and stops at y = 20 m.
STOP_AT_20 = np.array([[0.0, 5.0], [0.0, 10.0], [0.0, 15.0], [0.0, 20.0], [0.0, 20.0], [0.0, 20.0]])
CAR_LENGTH = 4.5


def parked(category="car", y=24.0, size=(CAR_LENGTH, 1.9), future=SWERVE) -> Frame:
    """A parked object in the ego lane at (0, y), aligned with the ego."""
    return make_frame(future=future, objects=[{"category": category, "xy": (0.0, y), "size": size}])


def evaluate_one(frame: Frame, trajectory, convention, collision="grid"):
    return evaluate_plans(
        [frame], {frame.token: Plan(frame.token, np.asarray(trajectory, float))}, convention, collision
    )


@pytest.mark.parametrize("convention", list(Convention))
def test_a_plan_one_metre_off_at_every_step_has_l2_one(convention):
    frame = make_frame(speed=8.0)
    result = evaluate_one(frame, frame.truth.future + np.array([1.0, 0.0]), convention)
    assert result.l2 == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0})
    assert result.collision == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}


def test_growing_error_is_read_at_step_2k_by_uniad_and_averaged_by_stp3():
    frame = make_frame(speed=8.0)
    errors = np.arange(1, 7, dtype=float)  # 1 m at step 1 .. 6 m at step 6
    trajectory = frame.truth.future + np.column_stack([errors, np.zeros(6)])
    assert evaluate_one(frame, trajectory, "uniad").l2 == pytest.approx({"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0})
    # ST-P3/VAD: mean of steps 1-2, 1-4, 1-6.
    assert evaluate_one(frame, trajectory, "stp3").l2 == pytest.approx({"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5})
    assert evaluate_one(frame, trajectory, "any").l2 == evaluate_one(frame, trajectory, "stp3").l2


@pytest.mark.parametrize("method", ["grid", "exact"])
def test_a_parked_car_collides_from_the_step_the_ego_reaches_it(method):
    frame = parked()
    objects = object_steps([frame], Convention.UNIAD.occupancy_classes)
    hits = trajectory_collisions(STOP_AT_20[None], objects, method)[0]
    assert hits.tolist() == [False, False, False, True, True, True]  # y = 20 reaches the car at 24, y = 15 does not
    assert not trajectory_collisions(SWERVE[None], objects, method).any()
    # Per step 0 0 0 1 1 1. UniAD reads steps 2, 4, 6; ST-P3 averages steps 1-2, 1-4, 1-6; "any" ORs them.
    expected = {
        "uniad": {"1s": 0.0, "2s": 100.0, "3s": 100.0, "avg": 200 / 3},
        "stp3": {"1s": 0.0, "2s": 25.0, "3s": 50.0, "avg": 25.0},
        "any": {"1s": 0.0, "2s": 100.0, "3s": 100.0, "avg": 200 / 3},
    }
    for convention, numbers in expected.items():
        assert evaluate_one(frame, STOP_AT_20, convention, method).collision == pytest.approx(numbers)


def test_exact_collision_begins_where_the_ego_box_meets_the_car():
    # Ego front at y + 0.5 + 4.084 / 2; car rear at 24 - 4.5 / 2: contact at y = 19.208 m.
    contact = 24.0 - CAR_LENGTH / 2 - EGO_FORWARD_OFFSET_M - EGO_LENGTH_M / 2
    objects = object_steps([parked()], Convention.UNIAD.occupancy_classes)
    for stop, collides in ((contact - 0.01, False), (contact + 0.01, True)):
        trajectory = STOP_AT_20.copy()
        trajectory[3:, 1] = stop
        assert trajectory_collisions(trajectory[None], objects, "exact")[0].tolist() == [False] * 3 + [collides] * 3


def test_steps_where_the_human_collides_are_excluded():
    # The human drives into the car from step 5 (y = 20); step 4 (y = 18) stays 1.2 m short.
    human = np.array([[0.0, 5.0], [0.0, 10.0], [0.0, 15.0], [0.0, 18.0], [0.0, 20.0], [0.0, 20.0]])
    frame = parked(future=human)
    for method in ("grid", "exact"):
        result = evaluate_one(frame, STOP_AT_20, "stp3", method)
        assert result.human_collision_steps[0].tolist() == [False] * 4 + [True, True]
        assert result.collision_steps[0].tolist() == [False, False, False, True, False, False]
        # The excluded steps count as no collision and stay in the denominator, as in VAD.
        assert result.collision == pytest.approx({"1s": 0.0, "2s": 25.0, "3s": 100 / 6, "avg": (25 + 100 / 6) / 3})
        assert evaluate_one(frame, STOP_AT_20, "uniad", method).collision == pytest.approx(
            {"1s": 0.0, "2s": 100.0, "3s": 0.0, "avg": 100 / 3}
        )
        assert evaluate_one(frame, STOP_AT_20, "any", method).collision["3s"] == 100.0


@pytest.mark.parametrize("method", ["grid", "exact"])
def test_pedestrians_count_in_stp3_and_any_but_not_uniad(method):
    frame = parked(category="pedestrian", y=22.0, size=(0.7, 0.7))
    assert evaluate_one(frame, STOP_AT_20, "uniad", method).collision["3s"] == 0.0
    assert evaluate_one(frame, STOP_AT_20, "stp3", method).collision["3s"] == 50.0
    assert evaluate_one(frame, STOP_AT_20, "any", method).collision["3s"] == 100.0


@pytest.mark.parametrize("category", ["barrier", "traffic_cone"])
def test_static_objects_never_collide(category):
    frame = parked(category=category, y=22.0, size=(1.0, 1.0))
    for convention in Convention:
        assert evaluate_one(frame, STOP_AT_20, convention).collision["avg"] == 0.0


def test_object_steps_with_unknown_ground_truth_are_not_occupied():
    frame = parked()
    mask = np.ones((1, 6), dtype=bool)
    mask[0, 4:] = False  # the car's track ends after step 4
    frame = Frame.build(frame.observation, dataclasses.replace(frame.truth, object_future_mask=mask))
    objects = object_steps([frame], Convention.STP3.occupancy_classes)
    for method in ("grid", "exact"):
        assert trajectory_collisions(STOP_AT_20[None], objects, method)[0].tolist() == [False] * 3 + [
            True,
            False,
            False,
        ]


def test_future_yaw_turns_the_object_box():
    # A long truck across the lane ahead, rotated by its future heading: at heading 0 it blocks x in
    # [-6, 6] at y = 23; at pi/2 it is 2 m wide and misses an ego at x = 3.
    frame = make_frame(
        future=SWERVE, objects=[{"category": "truck", "xy": (0.0, 23.0), "size": (12.0, 2.0), "yaw": 0.0}]
    )
    plan = np.array([[3.0, 5.0], [3.0, 10.0], [3.0, 15.0], [3.0, 20.0], [3.0, 20.0], [3.0, 20.0]])
    turning = np.zeros((1, 6))
    turning[0, 4:] = np.pi / 2
    turned = Frame.build(frame.observation, dataclasses.replace(frame.truth, object_future_yaw=turning))
    for method in ("grid", "exact"):
        objects = object_steps([turned], Convention.UNIAD.occupancy_classes)
        assert trajectory_collisions(plan[None], objects, method)[0].tolist() == [False] * 3 + [True, False, False]


def test_grid_and_exact_agree_on_clear_cases():
    rng = np.random.default_rng(4)
    frames, plans = [], {}
    for i in range(40):
        # Straight plans at 10 m/s (waypoints at y = 5k) and a car centred on y = 5k + 2.5: every
        # waypoint is then at least 1.2 m from first contact (y = car - 4.79) or last (car + 3.79),
        # and a plan 4 m to the side of the car passes 2.1 m clear of it.
        side = rng.choice([0.0, 3.5, -3.5])
        ahead = 5.0 * rng.integers(1, 6) + 2.5
        lateral = side + rng.choice([0.0, 4.0, -4.0])
        frame = make_frame(token=f"f{i}", future=SWERVE + [[14.0, 0.0]], objects=[{"xy": (side, ahead)}])
        frames.append(frame)
        plans[frame.token] = Plan(frame.token, np.column_stack([np.full(6, lateral), 5.0 * np.arange(1, 7)]))
    grid = evaluate_plans(frames, plans, "stp3", "grid")
    exact = evaluate_plans(frames, plans, "stp3", "exact")
    assert grid.collision_steps.any() and not grid.collision_steps.all()
    np.testing.assert_array_equal(grid.collision_steps, exact.collision_steps)


def test_no_frames_gives_none_not_nan():
    assert l2_by_horizon(np.zeros((0, 6)), "uniad") == {"1s": None, "2s": None, "3s": None, "avg": None}
    assert collision_by_horizon(np.zeros((0, 6), bool), "stp3")["avg"] is None
