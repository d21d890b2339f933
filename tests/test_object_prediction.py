"""The prediction models on hand-made objects: what each predicts, and what each refuses."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import (
    MAX_TURN_RAD,
    ObjectMotion,
    make_prediction_model,
    prediction_without_motion,
)

TIMES = 0.5 * np.arange(1, 7)


def _predict(name, positions, velocities, accelerations=None, yaw_rates=None):
    positions, velocities = np.asarray(positions, float), np.asarray(velocities, float)
    motion = None
    if accelerations is not None:
        yaw_rates = np.zeros(len(positions)) if yaw_rates is None else np.asarray(yaw_rates, float)
        motion = ObjectMotion(np.asarray(accelerations, float), yaw_rates)
    unknown = np.zeros((len(positions), 6, 2))
    return make_prediction_model(name).predict(
        positions, velocities, unknown, np.zeros((len(positions), 6), bool), None, motion
    )


@pytest.mark.parametrize("name", ["constant-deceleration", "constant-turn-rate"])
def test_braking_to_a_stop_along_the_velocity(name):
    # Diagonal at 5 m/s (3, 4), braking at 2 m/s^2: 2.5 s to stop, 6.25 m along (0.6, 0.8).
    future, mask = _predict(name, [[1.0, 2.0]], [[3.0, 4.0]], [-2.0])
    moving = np.minimum(TIMES, 2.5)
    travelled = 5 * moving - moving**2  # 6.25 m from 2.5 s on
    np.testing.assert_allclose(future[0], np.array([1.0, 2.0]) + travelled[:, None] * [0.6, 0.8], atol=1e-12)
    assert mask.all()


def test_constant_deceleration_is_constant_velocity_unless_braking():
    positions = [[0.0, 10.0], [3.5, -4.0], [0.0, 30.0]]
    velocities = [[0.0, 8.0], [0.5, 12.0], [0.0, 0.0]]
    accelerations = [2.5, 0.0, -3.0]  # speeding up, steady, standing and "braking"
    yaw_rates = [0.3, -0.2, 0.5]  # constant deceleration does not turn
    braking, _ = _predict("constant-deceleration", positions, velocities, accelerations, yaw_rates)
    constant, _ = _predict("constant-velocity", positions, velocities)
    np.testing.assert_allclose(braking, constant, atol=1e-12)
    np.testing.assert_allclose(braking[2], [[0.0, 30.0]] * 6)


def test_constant_turn_rate_drives_an_arc_until_the_turn_is_spent():
    # 10 m/s heading +y from the origin, turning left at 0.4 rad/s: a circle of radius 25 m about
    # (-25, 0), until the heading has turned MAX_TURN_RAD (2.5 s), then straight on.
    future, _ = _predict("constant-turn-rate", [[0.0, 0.0]], [[0.0, 10.0]], [0.0], [0.4])
    on_arc = TIMES <= MAX_TURN_RAD / 0.4
    radius = np.hypot(future[0, on_arc, 0] + 25.0, future[0, on_arc, 1])
    np.testing.assert_allclose(radius, 25.0, atol=0.01)
    np.testing.assert_allclose(np.hypot(*np.diff(future[0], axis=0).T), 5.0, atol=0.01)  # speed kept
    assert np.all(np.diff(future[0, :, 0]) < 0)  # ever further left
    last = future[0, -1] - future[0, -2]
    np.testing.assert_allclose(np.arctan2(last[1], last[0]), np.pi / 2 + MAX_TURN_RAD, atol=1e-9)
    # Turning right mirrors it; no turn is constant velocity.
    mirrored, _ = _predict("constant-turn-rate", [[0.0, 0.0]], [[0.0, 10.0]], [0.0], [-0.4])
    np.testing.assert_allclose(mirrored[0] * [-1, 1], future[0], atol=1e-9)
    straight, _ = _predict("constant-turn-rate", [[0.0, 0.0]], [[0.0, 10.0]], [0.0], [0.0])
    np.testing.assert_allclose(straight, _predict("constant-velocity", [[0.0, 0.0]], [[0.0, 10.0]])[0], atol=1e-12)


@pytest.mark.parametrize("name", ["constant-deceleration", "constant-turn-rate"])
def test_tracked_predictions_need_the_motion(name):
    with pytest.raises(GptDriverError, match="needs the objects' recent motion"):
        _predict(name, [[0.0, 0.0]], [[0.0, 1.0]])


@pytest.mark.parametrize("name", ["constant-velocity", "constant-deceleration", "constant-turn-rate"])
def test_no_objects_predict_nothing(name):
    future, mask = _predict(name, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    assert future.shape == (0, 6, 2) and mask.shape == (0, 6)


def test_prediction_names_and_sources_without_motion():
    with pytest.raises(
        GptDriverError, match="choose constant-velocity, constant-deceleration, constant-turn-rate, noisy-gt"
    ):
        make_prediction_model("oracle")
    assert not prediction_without_motion("noisy-gt", 0.3, 0.05, "the nuScenes import").needs_motion
    for name in ("constant-deceleration", "constant-turn-rate"):
        with pytest.raises(GptDriverError, match="which the nuScenes import does not give; choose constant-velocity"):
            prediction_without_motion(name, 0.3, 0.05, "the nuScenes import")
