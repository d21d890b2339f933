"""The reasoning labeler and meta actions on hand-built frames."""

import numpy as np
import pytest

from gptdriver.errors import FrameError, GptDriverError
from gptdriver.frames.types import Frame, GroundTruth
from gptdriver.language.meta_action import (
    Behaviour,
    MetaAction,
    MetaActionConfig,
    SpeedAction,
    classify_meta_action,
    meta_action,
)
from gptdriver.language.reasoning import ReasoningConfig, assistant_message, label_reasoning, notable_objects
from gptdriver.testing import make_frame

TIMES = 0.5 * np.arange(1, 7)


def _future(lateral_end: float, speed: float = 10.0) -> np.ndarray:
    """(6, 2): along a circular arc at constant ``speed`` that ends about ``lateral_end`` metres
    sideways (negative: to the left); straight ahead for 0."""
    arc = speed * TIMES
    if lateral_end == 0:
        return np.column_stack([np.zeros(6), arc])
    radius = arc[-1] ** 2 / (2 * abs(lateral_end))
    return np.column_stack([np.sign(lateral_end) * radius * (1 - np.cos(arc / radius)), radius * np.sin(arc / radius)])


def test_object_dead_ahead_is_notable_and_one_behind_is_not():
    frame = make_frame(
        speed=10.0,
        objects=[
            {"xy": (0.0, 25.0), "velocity": (0.0, -2.0)},  # beyond 20 m: not in the prompt, never notable
            {"xy": (0.0, -8.0), "velocity": (0.0, 10.0)},  # behind, keeping its distance
            {"xy": (0.3, 12.0)},  # stopped in the ego lane
            {"xy": (3.7, 12.0)},  # stopped in the next lane: beside the safe zone
        ],
    )
    reasoning = label_reasoning(frame)
    assert [obj.index for obj in reasoning.notable_objects] == [2]
    notable = reasoning.notable_objects[0]
    # Ego at 5 m per step: 12 - 5 = 7 m ahead at 0.5 s, inside 2.04 + 2.25 + 3 m.
    assert (notable.category, notable.time_s) == ("car", 0.5)
    text = assistant_message(frame)
    assert " - Notable Objects from Perception: car at (0.30,12.00)\n" in text
    assert "at the 0.5-second timestep\n" in text


def test_nothing_notable_writes_none_twice():
    frame = make_frame(objects=[{"xy": (-3.7, 10.0), "velocity": (0.0, 10.0)}])
    assert label_reasoning(frame).notable_objects == ()
    assert assistant_message(frame).startswith(
        "Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects from Prediction: None\n"
        "Meta Action: MOVE FORWARD WITH A CONSTANT SPEED\nTrajectory:\n[(0.00,5.00), "
    )


def test_predicted_positions_count_only_where_known():
    # A car cutting in from the next lane: only its predicted positions enter the safe zone.
    # Ego at 2 m per step; at 1.0 s the car is 2.4 m aside and 11 - 4 = 7 m ahead.
    cut_in = np.column_stack([np.linspace(3.0, 0.0, 6), 9.0 + np.arange(1, 7)])
    spec = {"xy": (3.7, 9.0), "predicted": cut_in}
    assert [o.time_s for o in notable_objects(make_frame(speed=4.0, objects=[spec]).observation)] == [1.0]
    masked = make_frame(speed=4.0, objects=[{**spec, "predicted_mask": [True, False, False, False, False, False]}])
    assert notable_objects(masked.observation) == ()


def test_margins_are_configurable():
    frame = make_frame(objects=[{"xy": (3.7, 12.0)}])
    assert notable_objects(frame.observation) == ()
    wide = ReasoningConfig(lateral_margin_m=2.0)
    assert [o.index for o in notable_objects(frame.observation, wide)] == [0]
    with pytest.raises(GptDriverError, match="forward_margin_m"):
        ReasoningConfig(forward_margin_m=-1.0)


@pytest.mark.parametrize(
    "future, speed, expected",
    [
        (_future(0.0), 10.0, "MOVE FORWARD WITH A CONSTANT SPEED"),
        (_future(-3.0), 10.0, "CHANGE LANE TO LEFT WITH A CONSTANT SPEED"),
        (_future(3.0), 10.0, "CHANGE LANE TO RIGHT WITH A CONSTANT SPEED"),
        (_future(-8.0), 10.0, "TURN LEFT WITH A CONSTANT SPEED"),
        (_future(8.0), 10.0, "TURN RIGHT WITH A CONSTANT SPEED"),
        (np.zeros((6, 2)), 0.0, "STOP"),
        (np.zeros((6, 2)), 10.0, "MOVE FORWARD WITH A DECELERATION TO ZERO"),
        (np.column_stack([np.zeros(6), 10 * TIMES - 0.5 * TIMES**2]), 10.0, "MOVE FORWARD WITH A DECELERATION"),
        (np.column_stack([np.zeros(6), 10 * TIMES - 1.5 * TIMES**2]), 10.0, "MOVE FORWARD WITH A QUICK DECELERATION"),
        (np.column_stack([np.zeros(6), 10 * TIMES + 1.0 * TIMES**2]), 10.0, "MOVE FORWARD WITH AN ACCELERATION"),
        (np.column_stack([np.zeros(6), 2 * TIMES + 2.0 * TIMES**2]), 2.0, "MOVE FORWARD WITH A QUICK ACCELERATION"),
    ],
)
def test_meta_action_rules(future, speed, expected):
    frame = make_frame(speed=speed, future=future)
    assert meta_action(frame) == expected
    assert MetaAction.from_text(expected).text == expected


def test_meta_action_thresholds_are_configurable():
    frame = make_frame(future=_future(-3.0))
    assert meta_action(frame, MetaActionConfig(forward_lateral_m=3.5)) == "MOVE FORWARD WITH A CONSTANT SPEED"
    assert meta_action(frame, ReasoningConfig(meta_action=MetaActionConfig(turn_lateral_m=2.5))) == (
        "TURN LEFT WITH A CONSTANT SPEED"
    )


def test_meta_action_reads_gptdriver_typo_and_rejects_nonsense():
    assert MetaAction.from_text("chane lane to left with a constant speed") == MetaAction(
        SpeedAction.CONSTANT, Behaviour.CHANGE_LANE_LEFT
    )
    assert MetaAction.from_text("FLY AWAY") is None
    assert MetaAction.from_text("MOVE FORWARD WITH STOP") is None


def test_path_that_returns_to_centre_moves_forward():
    future = np.column_stack([[1.0, 2.5, 3.0, 2.0, 1.0, 0.0], 10 * TIMES])
    history = make_frame().ego.history
    assert classify_meta_action(history, future).behaviour is Behaviour.FORWARD


def test_incomplete_future_has_no_target():
    frame = make_frame()
    truth = frame.truth
    partial = GroundTruth(
        future=truth.future,
        future_mask=np.array([True] * 5 + [False]),
        object_future=truth.object_future,
        object_future_mask=truth.object_future_mask,
        object_future_yaw=truth.object_future_yaw,
    )
    broken = Frame.build(frame.observation, partial)
    with pytest.raises(FrameError, match="incomplete"):
        assistant_message(broken)
    with pytest.raises(FrameError, match="incomplete"):
        meta_action(broken)


def test_typical_thoughts_are_written_as_the_labels_write_them():
    from gptdriver.language.reasoning import NotableObject, Reasoning, typical_thoughts

    none, one = typical_thoughts()
    label = Reasoning((), "STOP").thoughts_text()
    assert none.startswith(label.removesuffix("STOP\n")) and none.endswith("Trajectory:")
    car = NotableObject(index=0, category="car", position=(0.0, 0.0), time_s=0.0)
    assert one.startswith(Reasoning((car,), "STOP").thoughts_text().removesuffix("STOP\n"))
    assert " - Notable Objects from Perception: car at (0.00,0.00)\n" in one
    assert "within the safe zone of the ego-vehicle at the 0.0-second timestep\n" in one
