"""The prediction models on hand-made objects: what each predicts, and what each refuses."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import make_prediction_model, prediction_without_accelerations

TIMES = 0.5 * np.arange(1, 7)


def _predict(name, positions, velocities, accelerations=None):
    positions, velocities = np.asarray(positions, float), np.asarray(velocities, float)
    unknown = np.zeros((len(positions), 6, 2))
    model = make_prediction_model(name)
    return model.predict(positions, velocities, unknown, np.zeros((len(positions), 6), bool), None, accelerations)


def test_constant_deceleration_brakes_to_a_stop_along_the_velocity():
    # Diagonal at 5 m/s (3, 4), braking at 2 m/s^2: 2.5 s to stop, 6.25 m along (0.6, 0.8).
    future, mask = _predict("constant-deceleration", [[1.0, 2.0]], [[3.0, 4.0]], np.array([-2.0]))
    moving = np.minimum(TIMES, 2.5)
    travelled = 5 * moving - moving**2  # 6.25 m from 2.5 s on
    np.testing.assert_allclose(future[0], np.array([1.0, 2.0]) + travelled[:, None] * [0.6, 0.8], atol=1e-12)
    assert mask.all()
    # Beyond the stop it does not come back.
    assert np.all(np.diff(np.hypot(*(future[0] - [1.0, 2.0]).T)) >= 0)


def test_constant_deceleration_is_constant_velocity_unless_braking():
    positions = [[0.0, 10.0], [3.5, -4.0], [0.0, 30.0]]
    velocities = [[0.0, 8.0], [0.5, 12.0], [0.0, 0.0]]
    accelerations = np.array([2.5, 0.0, -3.0])  # speeding up, steady, standing and "braking"
    braking, _ = _predict("constant-deceleration", positions, velocities, accelerations)
    constant, _ = _predict("constant-velocity", positions, velocities)
    np.testing.assert_allclose(braking, constant, atol=1e-12)
    np.testing.assert_allclose(braking[2], [[0.0, 30.0]] * 6)


def test_constant_deceleration_needs_accelerations():
    with pytest.raises(GptDriverError, match="needs the objects' accelerations"):
        _predict("constant-deceleration", [[0.0, 0.0]], [[0.0, 1.0]])


def test_prediction_names_and_sources_without_accelerations():
    with pytest.raises(GptDriverError, match="choose constant-velocity, constant-deceleration, noisy-gt"):
        make_prediction_model("oracle")
    assert not prediction_without_accelerations("noisy-gt", 0.3, 0.05, "the nuScenes import").needs_accelerations
    with pytest.raises(
        GptDriverError, match="which the nuScenes import does not give; choose constant-velocity, noisy-gt"
    ):
        prediction_without_accelerations("constant-deceleration", 0.3, 0.05, "the nuScenes import")
