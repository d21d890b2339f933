"""The Frame: one planning moment, whatever its source.

All geometry is in the **ego frame at time t**: x to the right, y forward, metres, the ego's
reference point at the origin. Headings (box yaw) are counter-clockwise from +x in that frame, so a
vehicle driving the same way as the ego has yaw = pi/2.

A Frame is split in two on purpose:

* :class:`Observation` is what a planner may see: ego state and history, the perceived objects
  with their *predicted* futures, the mission command and, where the source has one, the map
  (:class:`~gptdriver.frames.roadmap.RoadMap`: nearby lanes and the route).
* :class:`GroundTruth` is what only training and evaluation may see: the human future and the
  objects' *ground-truth* futures.

Planners receive Observations, never Frames, so the ground truth cannot reach them by accident.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from gptdriver.errors import FrameError
from gptdriver.frames.categories import is_known
from gptdriver.frames.roadmap import RoadMap

FUTURE_STEPS = 6  # 3 s at 2 Hz
HISTORY_STEPS = 4  # 2 s at 2 Hz, before the current step
STEP_SECONDS = 0.5
FUTURE_TIMES = STEP_SECONDS * np.arange(1, FUTURE_STEPS + 1)  # (6,) seconds ahead of each waypoint


class Command(str, Enum):
    """The mission command. The order matches GPT-Driver's one-hot ``gt_ego_fut_cmd``."""

    RIGHT = "RIGHT"
    LEFT = "LEFT"
    FORWARD = "FORWARD"

    @property
    def one_hot_index(self) -> int:
        return list(Command).index(self)


def _array(token: str, name: str, value, shape: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    """Coerce ``value`` to an array of ``shape`` (None = any size) with finite values."""
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise FrameError(token, name, f"not numeric ({exc})") from None
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise FrameError(token, name, f"shape {array.shape}, expected {want}")
    if dtype is np.float64 and not np.all(np.isfinite(array)):
        raise FrameError(token, name, "contains NaN or inf")
    array.setflags(write=False)
    return array


def _optional_scalar(token: str, name: str, value) -> float | None:
    return None if value is None else _scalar(token, name, value)


def _scalar(token: str, name: str, value) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise FrameError(token, name, f"not a number: {value!r}") from None
    if not np.isfinite(number):
        raise FrameError(token, name, f"not finite: {number}")
    return number


@dataclass(frozen=True)
class EgoState:
    """The ego's own state at time t, in the ego frame.

    history: (5, 2) positions at t-2 s, t-1.5 s, t-1 s, t-0.5 s and t; the last row is (0, 0).
    velocity: (2,) vx, vy in m/s (vy is forward speed).
    acceleration: (2,) ax, ay in m/s^2 (CAN-bus style).
    yaw_rate: rad/s, counter-clockwise positive.
    can_speed: longitudinal speed from the CAN bus in m/s, None where the source has no CAN bus.
    steering_curvature: 1/m, None where the source has no CAN bus.
    length, width: metres.
    """

    history: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw_rate: float
    length: float
    width: float
    can_speed: float | None = None
    steering_curvature: float | None = None

    def validated(self, token: str) -> EgoState:
        return EgoState(
            history=_array(token, "ego.history", self.history, (HISTORY_STEPS + 1, 2)),
            velocity=_array(token, "ego.velocity", self.velocity, (2,)),
            acceleration=_array(token, "ego.acceleration", self.acceleration, (2,)),
            yaw_rate=_scalar(token, "ego.yaw_rate", self.yaw_rate),
            length=_positive(token, "ego.length", self.length),
            width=_positive(token, "ego.width", self.width),
            can_speed=_optional_scalar(token, "ego.can_speed", self.can_speed),
            steering_curvature=_optional_scalar(token, "ego.steering_curvature", self.steering_curvature),
        )


def _positive(token: str, name: str, value) -> float:
    number = _scalar(token, name, value)
    if number <= 0:
        raise FrameError(token, name, f"must be positive, got {number}")
    return number


@dataclass(frozen=True)
class PerceivedObjects:
    """N perceived objects, as a planner sees them.

    categories: N category names (``car``, ``vehicle.car``, ``human.pedestrian.adult``, ...).
    boxes: (N, 7) x, y, z, length, width, height, yaw; centre in the ego frame, yaw CCW from +x.
    velocities: (N, 2) m/s in the ego frame.
    predicted_future: (N, 6, 2) predicted positions at 0.5 s .. 3 s, ego frame.
    predicted_mask: (N, 6) bool, True where the prediction is known.
    """

    categories: tuple[str, ...]
    boxes: np.ndarray
    velocities: np.ndarray
    predicted_future: np.ndarray
    predicted_mask: np.ndarray

    def __len__(self) -> int:
        return len(self.categories)

    @staticmethod
    def empty() -> PerceivedObjects:
        return PerceivedObjects(
            categories=(),
            boxes=np.zeros((0, 7)),
            velocities=np.zeros((0, 2)),
            predicted_future=np.zeros((0, FUTURE_STEPS, 2)),
            predicted_mask=np.zeros((0, FUTURE_STEPS), dtype=bool),
        )

    def validated(self, token: str) -> PerceivedObjects:
        categories = tuple(str(c) for c in self.categories)
        for index, category in enumerate(categories):
            if not is_known(category):
                raise FrameError(token, f"objects.categories[{index}]", f"unknown category {category!r}")
        n = len(categories)
        boxes = _array(token, "objects.boxes", self.boxes, (n, 7))
        if n and np.any(boxes[:, 3:6] <= 0):
            raise FrameError(token, "objects.boxes", "length, width and height must be positive")
        return PerceivedObjects(
            categories=categories,
            boxes=boxes,
            velocities=_array(token, "objects.velocities", self.velocities, (n, 2)),
            predicted_future=_array(token, "objects.predicted_future", self.predicted_future, (n, FUTURE_STEPS, 2)),
            predicted_mask=_array(token, "objects.predicted_mask", self.predicted_mask, (n, FUTURE_STEPS), dtype=bool),
        )


@dataclass(frozen=True)
class Observation:
    """Everything a planner may see at one planning moment.

    road_map: the lanes near the ego and the route, ego frame; None where the source has no map.
    """

    token: str
    scene_id: str
    source: str
    timestamp: float
    ego: EgoState
    objects: PerceivedObjects
    command: Command
    road_map: RoadMap | None = None

    def validated(self) -> Observation:
        token = self.token
        if not isinstance(token, str) or not token:
            raise FrameError(str(token), "token", "must be a non-empty string")
        if not isinstance(self.scene_id, str) or not self.scene_id:
            raise FrameError(token, "scene_id", "must be a non-empty string")
        try:
            command = Command(self.command)
        except ValueError:
            raise FrameError(token, "command", f"must be one of LEFT, RIGHT, FORWARD, got {self.command!r}") from None
        return Observation(
            token=token,
            scene_id=self.scene_id,
            source=str(self.source),
            timestamp=_scalar(token, "timestamp", self.timestamp),
            ego=self.ego.validated(token),
            objects=self.objects.validated(token),
            command=command,
            road_map=None if self.road_map is None else self.road_map.validated(token),
        )


@dataclass(frozen=True)
class GroundTruth:
    """What happened: for training labels and evaluation only.

    future: (6, 2) the human (logged) ego positions at 0.5 s .. 3 s, ego frame.
    future_mask: (6,) bool, True where the logged future exists.
    object_future: (N, 6, 2) ground-truth object centres, aligned with the Observation's objects.
    object_future_mask: (N, 6) bool.
    object_future_yaw: (N, 6) ground-truth headings (CCW from +x); the current yaw where the source
        has no future heading.
    ego_crashed: the ego was in a collision at time t (kept, marked, and reported).
    """

    future: np.ndarray
    future_mask: np.ndarray
    object_future: np.ndarray
    object_future_mask: np.ndarray
    object_future_yaw: np.ndarray
    ego_crashed: bool = False

    def validated(self, token: str, n_objects: int) -> GroundTruth:
        return GroundTruth(
            future=_array(token, "truth.future", self.future, (FUTURE_STEPS, 2)),
            future_mask=_array(token, "truth.future_mask", self.future_mask, (FUTURE_STEPS,), dtype=bool),
            object_future=_array(token, "truth.object_future", self.object_future, (n_objects, FUTURE_STEPS, 2)),
            object_future_mask=_array(
                token, "truth.object_future_mask", self.object_future_mask, (n_objects, FUTURE_STEPS), dtype=bool
            ),
            object_future_yaw=_array(
                token, "truth.object_future_yaw", self.object_future_yaw, (n_objects, FUTURE_STEPS)
            ),
            ego_crashed=bool(self.ego_crashed),
        )


@dataclass(frozen=True)
class Frame:
    """One planning moment: what the planner sees, and what really happened.

    Build frames with :meth:`Frame.build`, which validates every field; a failure raises
    :class:`~gptdriver.errors.FrameError` naming the token and the field.
    """

    observation: Observation
    truth: GroundTruth

    @staticmethod
    def build(observation: Observation, truth: GroundTruth) -> Frame:
        observation = observation.validated()
        truth = truth.validated(observation.token, len(observation.objects))
        return Frame(observation=observation, truth=truth)

    # Shorthands for the fields everyone reads.
    @property
    def token(self) -> str:
        return self.observation.token

    @property
    def scene_id(self) -> str:
        return self.observation.scene_id

    @property
    def source(self) -> str:
        return self.observation.source

    @property
    def command(self) -> Command:
        return self.observation.command

    @property
    def ego(self) -> EgoState:
        return self.observation.ego

    @property
    def objects(self) -> PerceivedObjects:
        return self.observation.objects
