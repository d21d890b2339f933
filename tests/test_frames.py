"""Frames: ego-frame geometry, validation errors, and the GPT-Driver cache round trip."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gptdriver.errors import FrameError
from gptdriver.frames.geometry import (
    box_corners,
    command_from_future,
    world_heading_to_ego,
    world_to_ego,
    world_vectors_to_ego,
    wrap_angle,
    y_down_to_y_up,
)
from gptdriver.frames.types import FUTURE_STEPS, Command, Frame
from gptdriver.sources.gptdriver_cache.convert import frame_from_cache_entry, frame_to_cache_entry, heading_to_vad_yaw
from gptdriver.testing.factory import make_frame

# --- geometry ------------------------------------------------------------------------------------


def test_world_to_ego_known_rotation_and_translation():
    # Ego at (10, 5) heading north (pi/2): ego forward is world +y, ego right is world +x.
    ego_position, ego_heading = np.array([10.0, 5.0]), np.pi / 2
    points = np.array([[10.0, 8.0], [12.0, 5.0], [9.0, 4.0]])
    np.testing.assert_allclose(
        world_to_ego(points, ego_position, ego_heading), [[0.0, 3.0], [2.0, 0.0], [-1.0, -1.0]], atol=1e-12
    )
    # Heading east (0): forward is +x, right is -y.
    np.testing.assert_allclose(world_to_ego(np.array([[1.0, -2.0]]), np.zeros(2), 0.0), [[2.0, 1.0]], atol=1e-12)
    # 30 degrees: a point 1 m ahead along the heading is (0, 1).
    h = np.radians(30)
    np.testing.assert_allclose(
        world_to_ego(np.array([np.cos(h), np.sin(h)]) + 3, np.full(2, 3.0), h), [0.0, 1.0], atol=1e-12
    )


def test_vectors_and_headings_rotate_into_the_ego_frame():
    np.testing.assert_allclose(world_vectors_to_ego(np.array([0.0, 7.0]), np.pi / 2), [0.0, 7.0], atol=1e-12)
    assert world_heading_to_ego(0.3, 0.3) == pytest.approx(np.pi / 2)  # aligned with the ego
    assert world_heading_to_ego(np.pi / 2 + 0.3, 0.3) == pytest.approx(-np.pi)  # facing the ego's left (-x)
    assert -np.pi <= float(wrap_angle(np.pi)) < np.pi


def test_y_down_world_flips_points_and_headings():
    points, headings = y_down_to_y_up(np.array([[1.0, 2.0]]), np.array([0.5]))
    np.testing.assert_allclose(points, [[1.0, -2.0]])
    np.testing.assert_allclose(headings, [-0.5])


def _turn(direction: float, y_down: bool) -> np.ndarray:
    """Ego future (6, 2) in the ego frame for a car driving north that turns 90 degrees.

    direction +1 turns counter-clockwise in the world it is drawn in. The world is y-up, or
    screen-like y-down (then "counter-clockwise" in numbers is clockwise on screen).
    """
    radius, angles = 10.0, np.linspace(0, np.pi / 2, FUTURE_STEPS + 1)[1:]
    heading = np.pi / 2 if not y_down else -np.pi / 2  # "north" = up on the page in both
    centre = np.array([-direction * radius, 0.0]) if not y_down else np.array([direction * radius, 0.0])
    start_angle = heading - direction * np.pi / 2
    world = centre + radius * np.column_stack(
        [np.cos(start_angle + direction * angles), np.sin(start_angle + direction * angles)]
    )
    if y_down:
        world, heading = y_down_to_y_up(world, heading)
    return world_to_ego(world, np.zeros(2), float(heading))


def test_left_turn_has_negative_x_and_right_turn_positive():
    left, right = _turn(+1, y_down=False), _turn(-1, y_down=False)
    assert left[-1, 0] < -5 and left[-1, 1] > 5
    assert right[-1, 0] > 5 and right[-1, 1] > 5
    assert command_from_future(left) is Command.LEFT
    assert command_from_future(right) is Command.RIGHT
    assert command_from_future(np.column_stack([np.full(6, 1.0), np.arange(1, 7)])) is Command.FORWARD


def test_screen_world_turns_keep_their_side_after_the_flip():
    # On a y-down screen a heading that *decreases* turns left as the viewer sees it.
    assert command_from_future(_turn(-1, y_down=True)) is Command.LEFT
    assert command_from_future(_turn(+1, y_down=True)) is Command.RIGHT


def test_command_uses_the_last_valid_waypoint():
    future = np.column_stack([np.zeros(6), np.arange(1.0, 7.0)])
    future[-1] = [-9.0, 6.0]
    mask = np.array([True] * 5 + [False])
    assert command_from_future(future) is Command.LEFT
    assert command_from_future(future, mask) is Command.FORWARD
    assert command_from_future(future, np.zeros(6, bool)) is Command.FORWARD


def test_box_corners_follow_the_heading():
    corners = box_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]]))[0]
    np.testing.assert_allclose(corners[0], [-1.0, 2.0], atol=1e-12)  # front-left
    np.testing.assert_allclose(corners[2], [1.0, -2.0], atol=1e-12)  # rear-right


# --- validation ----------------------------------------------------------------------------------


def _rebuild(frame: Frame, observation=None, truth=None) -> Frame:
    return Frame.build(observation or frame.observation, truth or frame.truth)


@pytest.fixture()
def frame() -> Frame:
    return make_frame(token="tok-7", objects=[{"xy": (3.0, 10.0), "velocity": (0.0, 5.0)}])


def _raises(field: str):
    return pytest.raises(FrameError, match=rf"frame 'tok-7', field '{field}'")


def test_wrong_shape_names_token_and_field(frame):
    ego = replace(frame.ego, history=np.zeros((4, 2)))
    with _raises(r"ego\.history") as info:
        _rebuild(frame, observation=replace(frame.observation, ego=ego))
    assert "(4, 2)" in str(info.value) and info.value.field == "ego.history"
    with _raises(r"truth\.future"):
        _rebuild(frame, truth=replace(frame.truth, future=np.zeros((5, 2))))
    objects = replace(frame.objects, boxes=np.zeros((1, 6)))
    with _raises(r"objects\.boxes"):
        _rebuild(frame, observation=replace(frame.observation, objects=objects))


def test_nan_names_token_and_field(frame):
    velocity = np.array([0.0, np.nan])
    with _raises(r"ego\.velocity") as info:
        _rebuild(frame, observation=replace(frame.observation, ego=replace(frame.ego, velocity=velocity)))
    assert "NaN" in str(info.value)
    with _raises(r"ego\.yaw_rate"):
        _rebuild(frame, observation=replace(frame.observation, ego=replace(frame.ego, yaw_rate=float("inf"))))


def test_unknown_category_names_the_object(frame):
    objects = replace(frame.objects, categories=("spaceship",))
    with _raises(r"objects\.categories\[0\]") as info:
        _rebuild(frame, observation=replace(frame.observation, objects=objects))
    assert "spaceship" in str(info.value)


def test_bad_command_names_token_and_field(frame):
    with _raises("command") as info:
        _rebuild(frame, observation=replace(frame.observation, command="BACKWARD"))
    assert "BACKWARD" in str(info.value)


def test_object_arrays_must_agree_with_the_object_count(frame):
    with _raises(r"truth\.object_future"):
        _rebuild(frame, truth=replace(frame.truth, object_future=np.zeros((2, FUTURE_STEPS, 2))))
    objects = replace(frame.objects, boxes=np.array([[0, 5, 0, -1.0, 2, 1.5, 0]]))
    with _raises(r"objects\.boxes"):
        _rebuild(frame, observation=replace(frame.observation, objects=objects))


def test_validated_arrays_are_read_only(frame):
    with pytest.raises(ValueError):
        frame.ego.history[0, 0] = 1.0


# --- GPT-Driver cache ----------------------------------------------------------------------------


def _cache_frame() -> Frame:
    future = np.column_stack([-0.1 * np.arange(1, 7) ** 2, 5.0 * np.arange(1, 7)])
    frame = make_frame(
        token="cache-1",
        speed=10.0,
        acceleration=0.5,
        future=future,
        objects=[
            {"xy": (3.5, 12.0), "velocity": (0.0, 4.0)},
            {"xy": (-3.5, -8.0), "velocity": (1.0, 2.0), "category": "truck", "size": (9.0, 2.5), "yaw": 1.3},
        ],
    )
    ego = replace(frame.ego, can_speed=10.0, steering_curvature=0.01, yaw_rate=0.05)
    return Frame.build(replace(frame.observation, ego=ego), frame.truth)


def _assert_frames_close(a: Frame, b: Frame, mask=None) -> None:
    tol = dict(rtol=1e-5, atol=1e-5)  # float32 in the cache
    assert a.objects.categories == b.objects.categories and a.command == b.command
    np.testing.assert_allclose(a.objects.boxes[:, :6], b.objects.boxes[:, :6], **tol)
    np.testing.assert_allclose(wrap_angle(a.objects.boxes[:, 6] - b.objects.boxes[:, 6]), 0.0, **tol)
    np.testing.assert_allclose(a.objects.velocities, b.objects.velocities, **tol)
    mask = a.truth.object_future_mask if mask is None else mask
    np.testing.assert_array_equal(a.truth.object_future_mask, b.truth.object_future_mask)
    np.testing.assert_allclose(
        np.where(mask[..., None], a.truth.object_future, 0), np.where(mask[..., None], b.truth.object_future, 0), **tol
    )
    for name in ("history", "velocity", "acceleration"):
        np.testing.assert_allclose(getattr(a.ego, name), getattr(b.ego, name), **tol)
    for name in ("yaw_rate", "length", "width", "can_speed", "steering_curvature"):
        assert getattr(a.ego, name) == pytest.approx(getattr(b.ego, name), abs=1e-5)
    np.testing.assert_allclose(a.truth.future, b.truth.future, **tol)


def test_cache_round_trip_is_equal_within_float32():
    frame = _cache_frame()
    entry = frame_to_cache_entry(frame)
    assert all(value.dtype == np.float32 for key, value in entry.items() if key != "gt_names")
    back = frame_from_cache_entry(frame.token, entry, scene_id=frame.scene_id)
    _assert_frames_close(frame, back)
    np.testing.assert_allclose(back.objects.predicted_future, frame.truth.object_future, rtol=1e-5, atol=1e-5)


def test_cache_round_trip_keeps_waypoints_after_a_gap_in_the_mask():
    frame = _cache_frame()
    mask = np.ones((2, FUTURE_STEPS), bool)
    mask[0, [1, 4]] = False  # seen, missed, seen again
    gapped = Frame.build(frame.observation, replace(frame.truth, object_future_mask=mask))
    back = frame_from_cache_entry(gapped.token, frame_to_cache_entry(gapped))
    _assert_frames_close(gapped, back, mask)


def test_cache_box_yaw_convention():
    # A car aligned with the ego (heading pi/2) has VAD yaw -(pi/2) - pi/2 = -pi; sizes become (w, l, h).
    frame = make_frame(objects=[{"xy": (0.0, 10.0), "size": (4.5, 1.9)}, {"xy": (5.0, 0.0), "yaw": 0.0}])
    boxes = frame_to_cache_entry(frame)["gt_boxes"]
    assert wrap_angle(boxes[0, 6] + np.pi) == pytest.approx(0.0, abs=1e-6)
    assert boxes[1, 6] == pytest.approx(-np.pi / 2)  # heading +x (ego's right)
    np.testing.assert_allclose(boxes[0, 3:5], [1.9, 4.5], rtol=1e-6)
    assert heading_to_vad_yaw(np.pi / 2) == pytest.approx(-np.pi)


def test_cache_entry_missing_key_names_the_field():
    entry = frame_to_cache_entry(_cache_frame())
    del entry["gt_ego_his_trajs"]
    with pytest.raises(FrameError, match="gt_ego_his_trajs"):
        frame_from_cache_entry("cache-1", entry)
