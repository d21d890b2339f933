"""The plan tracker drives highway-env's kinematic vehicle along straight and curved plans."""

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from gptdriver.closedloop.controller import PlanTracker, lookahead_point, plan_to_world
from gptdriver.frames.geometry import world_to_ego, y_down_to_y_up

DT = 0.1
STEPS_PER_PLAN = 5
TIMES = 0.5 * np.arange(1, 7)


def to_ego(world_points, vehicle):
    """World points (highway-env, y down) into the vehicle's ego frame, via the shared geometry."""
    points, heading = y_down_to_y_up(world_points, vehicle.heading)
    return world_to_ego(points, y_down_to_y_up(vehicle.position), float(heading))


def drive(world_plan, speed, seconds, heading=0.0):
    """Replan every 0.5 s with ``world_plan(vehicle) -> (6, 2) world``, track it; the states visited."""
    vehicle = Vehicle(None, np.array([0.0, 0.0]), heading, speed)
    tracker = PlanTracker()
    states = []
    for step in range(int(round(seconds / DT))):
        if step % STEPS_PER_PLAN == 0:
            plan = plan_to_world(to_ego(world_plan(vehicle), vehicle), vehicle.position.copy(), vehicle.heading)
        elapsed = (step % STEPS_PER_PLAN) * DT
        acceleration, steering = tracker.control(plan, elapsed, vehicle.position, vehicle.heading, vehicle.speed, DT)
        vehicle.act({"acceleration": acceleration, "steering": steering})
        vehicle.step(DT)
        states.append((vehicle.position.copy(), vehicle.heading, vehicle.speed))
    return states


def test_plan_to_world_inverts_the_ego_frame():
    vehicle = Vehicle(None, np.array([10.0, 4.0]), 0.3, 20.0)
    world = np.array([[12.0, 5.0], [30.0, 9.0], [15.0, 0.0]])
    tracked = plan_to_world(to_ego(world, vehicle), vehicle.position, vehicle.heading)
    assert tracked.points[0] == pytest.approx(vehicle.position)
    assert tracked.points[1:] == pytest.approx(world)
    assert tracked.times == pytest.approx([0.0, 0.5, 1.0, 1.5])


def test_follows_a_straight_plan_into_the_next_lane_and_to_a_new_speed():
    # Start at 15 m/s in the lane at y = 0; the plan runs along y = 4 (the next lane) at 20 m/s.
    def plan(vehicle):
        return np.column_stack([vehicle.position[0] + 20.0 * TIMES, np.full(6, 4.0)])

    states = drive(plan, speed=15.0, seconds=8.0)
    lateral_error = np.array([abs(p[1] - 4.0) for p, _, _ in states])
    speeds = np.array([s for _, _, s in states])
    assert lateral_error[-30:].max() < 0.1  # settled in the new lane
    assert lateral_error.max() < 4.2  # no overshoot past the target lane
    assert abs(speeds[-1] - 20.0) < 0.5
    assert speeds.max() < 21.0


@pytest.mark.parametrize("turn", [+1.0, -1.0])
def test_follows_a_curved_plan(turn):
    radius, speed = 40.0, 12.0
    centre = np.array([0.0, turn * radius])  # the vehicle at the origin heads along +x, tangent to the circle

    def plan(vehicle):
        angle = np.arctan2(vehicle.position[1] - centre[1], vehicle.position[0] - centre[0])
        angles = angle + turn * speed * TIMES / radius
        return centre + radius * np.column_stack([np.cos(angles), np.sin(angles)])

    states = drive(plan, speed=speed, seconds=15.0)  # more than half a turn
    radial_error = [abs(np.linalg.norm(p - centre) - radius) for p, _, _ in states]
    assert max(radial_error) < 0.3
    assert abs(states[-1][2] - speed) < 0.3


def test_a_standing_plan_brakes_to_a_stop_without_steering():
    states = drive(lambda vehicle: np.tile(vehicle.position, (6, 1)), speed=10.0, seconds=4.0)
    assert states[-1][2] < 0.5
    assert all(abs(p[1]) < 1e-9 for p, _, _ in states)


def test_lookahead_extends_past_the_end_and_ignores_an_empty_path():
    path = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert lookahead_point(path, np.array([5.0, 1.0]), 3.0) == pytest.approx([8.0, 0.0])
    assert lookahead_point(path, np.array([9.0, 0.0]), 5.0) == pytest.approx([14.0, 0.0])
    assert lookahead_point(np.zeros((7, 2)), np.zeros(2), 5.0) is None


def test_normalised_commands_map_the_action_ranges_onto_minus_one_to_one():
    tracker = PlanTracker()
    assert tracker.normalised(5.0, np.pi / 4) == pytest.approx([1.0, 1.0])
    assert tracker.normalised(-5.0, 0.0) == pytest.approx([-1.0, 0.0])
    assert tracker.normalised(50.0, -10.0) == pytest.approx([1.0, -1.0])
