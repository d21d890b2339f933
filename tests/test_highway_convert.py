"""VehicleLog -> Observation / Frame on hand-made logs (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import make_prediction_model
from gptdriver.frames.types import Command
from gptdriver.sources.highway.convert import frame_at, frame_steps, frame_token, observation_at
from gptdriver.sources.highway.recorder import VehicleInfo, VehicleLog, VehicleSample

CV = make_prediction_model("constant-velocity")


def _sample(time, states, crashed=()):
    """states: {id: (x, y, heading, speed)} in the y-up world."""
    ids = np.array(sorted(states))
    xyhs = np.array([states[i] for i in ids], dtype=float)
    headings, speeds = xyhs[:, 2], xyhs[:, 3]
    return VehicleSample(
        time=time,
        ids=ids,
        positions=xyhs[:, :2],
        headings=headings,
        speeds=speeds,
        velocities=speeds[:, None] * np.column_stack([np.cos(headings), np.sin(headings)]),
        steering=np.zeros(len(ids)),
        crashed=np.array([i in crashed for i in ids]),
        lanes=tuple("a>b>0" for _ in ids),
    )


def _straight_log(n=14, gone_after=7, crash_at=None):
    """Ego 0 drives north at 10 m/s from (100, 0); car 1 ahead-right at 8 m/s; car 2 behind-left
    leaves the road after ``gone_after``; truck 3 is 80 m ahead, out of range."""
    log = VehicleLog(scene_id="highway-s0-0001", ego_id=0)
    log.vehicles = {
        0: VehicleInfo(5.0, 2.0, "car"),
        1: VehicleInfo(5.0, 2.0, "car"),
        2: VehicleInfo(5.0, 2.0, "car"),
        3: VehicleInfo(10.0, 2.5, "truck"),
    }
    north = np.pi / 2
    for k in range(n):
        t = 0.5 * k
        states = {
            0: (100.0, 10 * t, north, 10.0),
            1: (103.5, 20 + 8 * t, north, 8.0),
            3: (100.0, 80 + 10 * t, north, 10.0),
        }
        if k <= gone_after:
            states[2] = (96.5, -10 + 12 * t, north, 12.0)
        crashed = (0,) if crash_at is not None and k >= crash_at else ()
        log.samples.append(_sample(t, states, crashed))
    return log


def test_frame_steps_need_two_seconds_before_and_three_after():
    assert list(frame_steps(_straight_log(14))) == [4, 5, 6, 7]
    assert list(frame_steps(_straight_log(10))) == []


def test_straight_drive_in_the_ego_frame():
    log = _straight_log()
    frame = frame_at(log, 4, prediction=CV, rng=np.random.default_rng(0), source="highway-env:highway")
    assert frame.token == frame_token(log.scene_id, 4) == "highway-s0-0001-t004"
    assert frame.scene_id == "highway-s0-0001" and frame.observation.timestamp == 2.0
    np.testing.assert_allclose(frame.ego.history, [[0, -20], [0, -15], [0, -10], [0, -5], [0, 0]], atol=1e-9)
    np.testing.assert_allclose(frame.truth.future, np.column_stack([np.zeros(6), 5.0 * np.arange(1, 7)]), atol=1e-9)
    np.testing.assert_allclose(frame.ego.velocity, [0, 10], atol=1e-9)
    np.testing.assert_allclose(frame.ego.acceleration, [0, 0], atol=1e-9)
    assert frame.ego.can_speed == 10.0 and frame.ego.yaw_rate == pytest.approx(0.0)
    assert frame.ego.steering_curvature == pytest.approx(0.0) and frame.ego.length == 5.0
    assert frame.command is Command.FORWARD and not frame.truth.ego_crashed

    # Objects: within 50 m only, nearest first. Car 2 (behind-left) then car 1 (ahead-right).
    assert frame.objects.categories == ("car", "car")
    boxes = frame.objects.boxes
    np.testing.assert_allclose(boxes[0, :2], [-3.5, -10 + 24 - 20], atol=1e-9)
    np.testing.assert_allclose(boxes[1, :2], [3.5, 20 + 16 - 20], atol=1e-9)
    np.testing.assert_allclose(boxes[:, 3:6], [[5.0, 2.0, 1.5]] * 2)
    np.testing.assert_allclose(boxes[:, 6], np.pi / 2)  # aligned with the ego
    np.testing.assert_allclose(frame.objects.velocities, [[0, 12], [0, 8]], atol=1e-9)
    # Car 1 is seen for the whole future, car 2 leaves the road after step 7 (3 future steps).
    np.testing.assert_array_equal(frame.truth.object_future_mask, [[True] * 3 + [False] * 3, [True] * 6])
    # Futures are in the ego frame at t, which stays put: car 1 gains 4 m per step, car 2 6 m.
    np.testing.assert_allclose(frame.truth.object_future[1, :, 1], 16 + 4.0 * np.arange(1, 7), atol=1e-9)
    np.testing.assert_allclose(frame.truth.object_future[0, :3, 1], -6 + 6.0 * np.arange(1, 4), atol=1e-9)
    np.testing.assert_allclose(frame.truth.object_future_yaw, np.pi / 2)
    # Constant-velocity prediction: current centre + velocity * t, known throughout.
    np.testing.assert_allclose(frame.objects.predicted_future[1, :, 1], 16 + 8 * 0.5 * np.arange(1, 7), atol=1e-9)
    assert frame.objects.predicted_mask.all()


def test_range_is_configurable():
    log = _straight_log()
    frame = frame_at(log, 4, prediction=CV, rng=np.random.default_rng(0), object_range_m=100.0)
    assert frame.objects.categories == ("car", "car", "truck")
    assert frame.objects.boxes[2, 3] == 10.0


def test_noisy_prediction_hides_what_left_the_road():
    log = _straight_log()
    noisy = make_prediction_model("noisy-gt", noise_std_per_second=0.5, miss_rate=0.0)
    frame = frame_at(log, 4, prediction=noisy, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(frame.objects.predicted_mask, frame.truth.object_future_mask)
    error = np.abs(frame.objects.predicted_future - frame.truth.object_future)[frame.truth.object_future_mask]
    assert 0 < error.max() < 5
    again = frame_at(log, 4, prediction=noisy, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again.objects.predicted_future, frame.objects.predicted_future)


def test_crash_is_marked():
    log = _straight_log(crash_at=6)
    assert not frame_at(log, 5, prediction=CV, rng=np.random.default_rng(0)).truth.ego_crashed
    assert frame_at(log, 6, prediction=CV, rng=np.random.default_rng(0)).truth.ego_crashed


def _turning_log(yaw_rate: float, n=12, speed=8.0, steering=0.1):
    """The ego drives an arc at constant speed and yaw rate (CCW positive) in the y-up world."""
    log = VehicleLog(scene_id="intersection-s0-0000", ego_id=0)
    log.vehicles = {0: VehicleInfo(5.0, 2.0, "car")}
    radius = speed / abs(yaw_rate)
    for k in range(n):
        t = 0.5 * k
        heading = 0.3 + yaw_rate * t
        # Centre to the left of the heading for a left turn, to the right for a right turn.
        side = np.sign(yaw_rate)
        centre = np.array([-np.sin(0.3), np.cos(0.3)]) * radius * side
        position = centre + radius * side * np.array([np.sin(heading), -np.cos(heading)])
        sample = _sample(t, {0: (*position, heading, speed)})
        log.samples.append(VehicleSample(**{**sample.__dict__, "steering": np.array([steering * side])}))
    return log


@pytest.mark.parametrize("yaw_rate, command", [(0.4, Command.LEFT), (-0.4, Command.RIGHT)])
def test_turns_have_the_right_sign(yaw_rate, command):
    frame = frame_at(_turning_log(yaw_rate), 4, prediction=CV, rng=np.random.default_rng(0))
    assert frame.command is command
    assert np.sign(frame.truth.future[-1, 0]) == -np.sign(yaw_rate)  # left turn: x < 0
    assert np.sign(frame.ego.history[0, 0]) == -np.sign(yaw_rate)  # it came from that side too
    assert frame.ego.yaw_rate == pytest.approx(yaw_rate)
    # Centripetal acceleration points into the turn; speed is constant.
    np.testing.assert_allclose(frame.ego.acceleration, [-8.0 * yaw_rate, 0.0], atol=1e-9)
    assert np.sign(frame.ego.steering_curvature) == np.sign(yaw_rate)
    assert frame.ego.steering_curvature == pytest.approx(
        2 * np.sin(np.arctan(0.5 * np.tan(0.1))) / 5.0 * np.sign(yaw_rate)
    )


def test_observation_at_uses_history_only():
    log = _straight_log(n=6)  # a live episode: nothing after the last sample
    observation = observation_at(log, 5, command=Command.LEFT, prediction=CV, rng=np.random.default_rng(0))
    assert observation.command is Command.LEFT and observation.token == "highway-s0-0001-t005"
    np.testing.assert_allclose(observation.ego.history[:, 1], [-20, -15, -10, -5, 0], atol=1e-9)
    assert observation.objects.predicted_mask.all() and len(observation.objects) == 2
    # The same sample as a Frame (once the future exists) gives the same observation arrays.
    frame = frame_at(_straight_log(), 5, prediction=CV, rng=np.random.default_rng(0))
    np.testing.assert_allclose(observation.objects.boxes, frame.objects.boxes)
    np.testing.assert_allclose(observation.objects.predicted_future, frame.objects.predicted_future)


def test_missing_history_or_future_is_a_clear_error():
    log = _straight_log()
    with pytest.raises(GptDriverError, match="step 3 needs 4 earlier samples"):
        observation_at(log, 3, command=Command.FORWARD, prediction=CV, rng=np.random.default_rng(0))
    with pytest.raises(GptDriverError, match="needs 6 later samples"):
        frame_at(log, 8, prediction=CV, rng=np.random.default_rng(0))


def test_live_observation_refuses_a_ground_truth_prediction():
    with pytest.raises(GptDriverError, match="noisy-gt"):
        observation_at(
            _straight_log(),
            5,
            command=Command.FORWARD,
            prediction=make_prediction_model("noisy-gt"),
            rng=np.random.default_rng(0),
        )


def _braking_log():
    """Ego 0 drives north at 10 m/s; car 1, 20 m ahead at 10 m/s, brakes at 8 m/s^2 over the last
    0.5 s (to 6 m/s); car 2 appears beside the ego in the last sample (no speed before it)."""
    log = VehicleLog(scene_id="highway-s0-0002", ego_id=0)
    log.vehicles = {i: VehicleInfo(5.0, 2.0, "car") for i in range(3)}
    north = np.pi / 2
    for k in range(6):
        t = 0.5 * k
        states = {0: (100.0, 10 * t, north, 10.0), 1: (100.0, 20 + 10 * t, north, 10.0)}
        if k == 5:
            states[1] = (100.0, 20 + 10 * t - 1.0, north, 6.0)
            states[2] = (103.5, 10 * t, north, 4.0)
        log.samples.append(_sample(t, states))
    return log


def test_constant_deceleration_sees_the_car_ahead_brake():
    log = _braking_log()
    braking = observation_at(
        log, 5, command=Command.FORWARD, prediction=make_prediction_model("constant-deceleration"), rng=None
    )
    constant = observation_at(log, 5, command=Command.FORWARD, prediction=CV, rng=None)
    ahead = int(np.argmax(braking.objects.boxes[:, 1]))
    beside = 1 - ahead
    # 6 m/s, braking at 8 m/s^2: stopped after 0.75 s and 2.25 m, where constant velocity goes on.
    np.testing.assert_allclose(braking.objects.predicted_future[ahead, :, 1] - 19.0, [2.0] + [2.25] * 5, atol=1e-9)
    np.testing.assert_allclose(
        constant.objects.predicted_future[ahead, :, 1] - 19.0, 6.0 * 0.5 * np.arange(1, 7), atol=1e-9
    )
    np.testing.assert_allclose(
        braking.objects.predicted_future[:, :, 0], constant.objects.predicted_future[:, :, 0], atol=1e-9
    )
    # A car seen for the first time has no known change of speed: constant velocity.
    np.testing.assert_allclose(
        braking.objects.predicted_future[beside], constant.objects.predicted_future[beside], atol=1e-12
    )


def test_constant_turn_rate_sees_a_car_turn_in():
    """Car 1, 15 m ahead-right at 8 m/s, turned 0.2 rad to the left over the last 0.5 s."""
    log = VehicleLog(scene_id="roundabout-s0-0003", ego_id=0)
    log.vehicles = {i: VehicleInfo(5.0, 2.0, "car") for i in range(2)}
    north = np.pi / 2
    for k in range(6):
        states = {0: (100.0, 5.0 * k, north, 10.0), 1: (104.0, 15.0 + 4.0 * k, north + (0.2 if k == 5 else 0.0), 8.0)}
        log.samples.append(_sample(0.5 * k, states))
    turning, straight = (
        observation_at(log, 5, command=Command.FORWARD, prediction=make_prediction_model(name), rng=None)
        for name in ("constant-turn-rate", "constant-deceleration")
    )
    path, line = turning.objects.predicted_future[0], straight.objects.predicted_future[0]
    # Both leave along its heading, 0.2 rad left of the ego's; the turning one keeps turning left.
    np.testing.assert_allclose(line[-1] - line[0], 8.0 * 2.5 * np.array([-np.sin(0.2), np.cos(0.2)]), atol=1e-9)
    assert np.all(path[1:, 0] < line[1:, 0]) and path[-1, 0] < line[-1, 0] - 5.0


@pytest.mark.slow  # simulates roundabout scenes
def test_route_command_follows_roundabout_exits_from_any_lane():
    """highway-env's route lookup indexes a missing lane for an ego in an inner lane before a road
    with fewer lanes; route_command must name an existing lane and always give a command."""
    from gptdriver.sources.highway.config import SimulationConfig
    from gptdriver.sources.highway.ego import build_scene, leaving_map, route_command

    seen = set()
    for seed in range(6):
        env, ego, _ = build_scene(SimulationConfig(env="roundabout", scenes=1, seed=seed).resolved(), seed)
        for _ in range(120):
            env.step(0)
            seen.add(route_command(ego))
            if leaving_map(ego) or ego.crashed:
                break
    assert len(seen) >= 2
