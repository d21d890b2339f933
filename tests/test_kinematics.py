"""Synthetic kinematics frames (numeracy pretraining): exact motion, determinism, dataset and CLI."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset.store import load_dataset
from gptdriver.frames.geometry import command_from_future
from gptdriver.frames.types import FUTURE_TIMES, Command
from gptdriver.language.parser import parse_output
from gptdriver.language.prompts import PromptEncoder
from gptdriver.language.reasoning import assistant_message
from gptdriver.sources.synthetic_kinematics import KinematicsConfig, KinematicsDraw, ctra_samples, kinematics_frames

HISTORY_TIMES = np.array([-2.0, -1.5, -1.0, -0.5])


def _draw(speed, acceleration, yaw_rate) -> KinematicsDraw:
    n = len(speed)
    return KinematicsDraw(
        speed=np.asarray(speed, float),
        acceleration=np.asarray(acceleration, float),
        yaw_rate=np.asarray(yaw_rate, float),
        length=np.full(n, 4.5),
        width=np.full(n, 1.9),
    )


def test_straight_motion_follows_the_constant_acceleration_formula():
    positions, speeds = ctra_samples(_draw([10.0, 20.0], [1.5, -1.0], [0.0, 0.0]))
    for row, (v, a) in enumerate([(10.0, 1.5), (20.0, -1.0)]):
        np.testing.assert_allclose(positions[row, 5:, 1], v * FUTURE_TIMES + 0.5 * a * FUTURE_TIMES**2, atol=0.01)
        np.testing.assert_allclose(positions[row, :4, 1], v * HISTORY_TIMES + 0.5 * a * HISTORY_TIMES**2, atol=0.01)
        np.testing.assert_allclose(positions[row, :, 0], 0.0, atol=1e-9)
        np.testing.assert_allclose(speeds[row, 5:], v + a * FUTURE_TIMES, atol=1e-9)
    np.testing.assert_array_equal(positions[:, 4], 0.0)


def test_a_braking_ego_stops_and_an_accelerating_one_was_standing():
    positions, speeds = ctra_samples(_draw([4.0, 1.0], [-4.0, 2.0], [0.0, 0.0]))
    # 4 m/s braking at 4 m/s^2 stops after 1 s and 2 m, and stays there.
    np.testing.assert_allclose(positions[0, 5:, 1], [1.5, 2.0, 2.0, 2.0, 2.0, 2.0], atol=0.01)
    assert speeds[0, 5:].min() == 0.0
    # 1 m/s accelerating at 2 m/s^2 was standing still from 0.5 s before the frame: no reversing history.
    np.testing.assert_allclose(positions[1, :4, 1], -0.25, atol=0.01)
    assert np.all(np.diff(positions[:, :, 1], axis=1) >= -1e-9)


def test_a_turn_at_constant_speed_stays_on_its_circle_and_turns_the_right_way():
    speed, yaw_rate = 10.0, 0.2  # radius 50 m, counter-clockwise: to the left, -x
    positions, _ = ctra_samples(_draw([speed, speed], [0.0, 0.0], [yaw_rate, -yaw_rate]))
    radius = speed / yaw_rate
    left_centre, right_centre = np.array([-radius, 0.0]), np.array([radius, 0.0])
    np.testing.assert_allclose(np.linalg.norm(positions[0] - left_centre, axis=1), radius, atol=0.01)
    np.testing.assert_allclose(np.linalg.norm(positions[1] - right_centre, axis=1), radius, atol=0.01)
    assert positions[0, -1, 0] < -2 and positions[1, -1, 0] > 2
    # The arc length covered in 3 s is speed x 3 s.
    np.testing.assert_allclose(radius * 3 * yaw_rate, speed * 3)


def test_frames_state_the_motion_they_follow():
    frames = kinematics_frames(KinematicsConfig(frames=200, seed=4))
    assert {f.source for f in frames} == {"kinematics"}
    assert len({f.scene_id for f in frames}) == 200
    for frame in frames:
        ego = frame.observation.ego
        assert len(frame.observation.objects) == 0
        assert frame.command == command_from_future(frame.truth.future)
        assert ego.can_speed == pytest.approx(ego.velocity[1])
        # The centripetal part of the acceleration is -v w, as the highway-env source reports it.
        assert ego.acceleration[0] == pytest.approx(-ego.velocity[1] * ego.yaw_rate)
        if ego.velocity[1] + 0.5 * ego.acceleration[1] > 0:  # still moving at 0.5 s: v t + a t^2 / 2 along its arc
            step = np.linalg.norm(frame.truth.future[0])
            assert step == pytest.approx(0.5 * ego.velocity[1] + 0.125 * ego.acceleration[1], abs=0.02)
    commands = {f.command for f in frames}
    assert commands == {Command.LEFT, Command.RIGHT, Command.FORWARD}
    straight = [f for f in frames if f.observation.ego.yaw_rate == 0.0]
    assert 0.35 < len(straight) / len(frames) < 0.65
    lateral = max(abs(f.observation.ego.acceleration[0]) for f in frames)
    assert lateral <= 4.0 + 1e-9


def test_the_seed_decides_the_frames():
    first, again = (
        kinematics_frames(KinematicsConfig(frames=20, seed=1)),
        kinematics_frames(KinematicsConfig(frames=20, seed=1)),
    )
    other = kinematics_frames(KinematicsConfig(frames=20, seed=2))
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.truth.future, b.truth.future)
    assert not np.allclose(first[0].truth.future, other[0].truth.future)


def test_a_frame_becomes_a_prompt_and_a_target_that_parses_back():
    frame = kinematics_frames(KinematicsConfig(frames=3, seed=0))[1]
    prompt = PromptEncoder().user_message(frame.observation)
    assert "Ego-States" in prompt and "Mission Goal" in prompt
    answer = parse_output(assistant_message(frame), strict=True)
    assert answer.ok and answer.notable_objects == []
    np.testing.assert_allclose(answer.trajectory, frame.truth.future, atol=0.006)


def test_cli_writes_a_dataset_with_its_splits(capsys, tmp_path):
    out = tmp_path / "kin"
    assert main(["kinematics", "--frames", "100", "--seed", "3", "--val-fraction", "0.2", "--out", str(out)]) == 0
    assert "wrote 100 kinematics frames" in capsys.readouterr().out
    dataset = load_dataset(out)
    assert len(dataset.frames) == 100
    assert len(dataset.splits["val"]) == 20 and len(dataset.splits["train"]) == 80
    assert dataset.manifest["config"]["seed"] == 3
    assert main(["kinematics", "--frames", "10", "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--frames", "0"], "frames: Input should be greater than or equal to 1"),
        (["--max-speed", "-1"], "max_speed"),
        (["--min-acceleration", "2"], "min_acceleration"),
        (["--straight-fraction", "1.5"], "straight_fraction"),
        (["--val-fraction", "1"], "val_fraction"),
    ],
)
def test_bad_options_are_one_line_errors(capsys, tmp_path, args, fragment):
    code = main(["kinematics", "--out", str(tmp_path / "kin"), *args])
    err = capsys.readouterr().err
    assert code == 1 and fragment in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "kin").exists()
