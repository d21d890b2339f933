"""Box geometry of collisions: the ego box, the object table, and the exact box-vs-box test.

Shared by the evaluation (which builds the table from the objects' *ground-truth* futures, and
adds the grid method and the metric conventions, :mod:`gptdriver.evaluation.collision`) and by the
planner's self-reflection (which builds it from the *predicted* futures an Observation holds, the
only ones a planner may see, :mod:`gptdriver.planners.reflection`).

* **Ego box**: 4.084 m x 1.85 m, axis-aligned in the ego frame, its centre 0.5 m ahead of the
  waypoint (VAD's planning metric).
* **Object table** (:class:`ObjectSteps`): one row per (frame, object, future step) whose position
  is known and whose occupancy class is counted, with the size of the object's current box.
* **Exact test**: the ego box at a waypoint against every object box of the same frame and step,
  with shapely; touching counts as a collision.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from gptdriver.frames.categories import OccupancyClass, occupancy_class
from gptdriver.frames.geometry import box_corners
from gptdriver.frames.types import FUTURE_STEPS, FUTURE_TIMES, STEP_SECONDS, Frame, PerceivedObjects

EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85
EGO_FORWARD_OFFSET_M = 0.5  # the ego box centre lies ahead of the LiDAR origin

# A predicted object moving less than this in one step keeps the heading it had (at first its box's yaw).
MIN_HEADING_MOTION_M = 0.05


@dataclass(frozen=True)
class ObjectFutures:
    """Where the N objects of one frame are at the 6 future steps.

    centre: (N, 6, 2) ego frame metres; yaw: (N, 6) CCW from +x; known: (N, 6) bool.
    """

    centre: np.ndarray
    yaw: np.ndarray
    known: np.ndarray


def truth_futures(frame: Frame) -> ObjectFutures:
    """The objects' ground-truth futures (what evaluation scores against)."""
    truth = frame.truth
    return ObjectFutures(truth.object_future, truth.object_future_yaw, truth.object_future_mask)


def predicted_futures(objects: PerceivedObjects) -> ObjectFutures:
    """The objects' predicted futures (what a planner may see). The heading at a step is the
    direction of the predicted motion into it (from the last known position, at first the box
    centre); where the object moves less than :data:`MIN_HEADING_MOTION_M`, it keeps its heading
    before (at first its current yaw)."""
    centre = np.asarray(objects.predicted_future, dtype=np.float64)
    known = np.asarray(objects.predicted_mask, dtype=bool)
    heading = np.asarray(objects.boxes[:, 6], dtype=np.float64).copy()  # (N,)
    last = np.asarray(objects.boxes[:, :2], dtype=np.float64).copy()  # (N, 2)
    yaw = np.zeros(known.shape)
    for step in range(known.shape[1]):
        motion = centre[:, step] - last
        moving = known[:, step] & (np.hypot(motion[:, 0], motion[:, 1]) >= MIN_HEADING_MOTION_M)
        heading = np.where(moving, np.arctan2(motion[:, 1], motion[:, 0]), heading)
        last = np.where(known[:, step, None], centre[:, step], last)
        yaw[:, step] = heading
    return ObjectFutures(centre, yaw, known)


@dataclass(frozen=True)
class ObjectSteps:
    """Object boxes of many frames, one row per (frame, object, future step) counted.

    waypoint: (M,) index of the (frame, step) pair, ``frame * 6 + step`` (``frame * S + step`` for
        futures of S steps).
    obj: (M,) index of the object among its frame's objects.
    centre: (M, 2) ego frame metres; yaw: (M,) CCW from +x; length, width: (M,) metres.
    n_frames: how many frames the table covers.
    """

    waypoint: np.ndarray
    obj: np.ndarray
    centre: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    n_frames: int

    def __len__(self) -> int:
        return len(self.waypoint)

    def corners(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 4, 2) box corners in ego-frame metres of the given rows."""
        boxes = np.zeros((len(rows), 7))
        boxes[:, :2], boxes[:, 6] = self.centre[rows], self.yaw[rows]
        boxes[:, 3], boxes[:, 4] = self.length[rows], self.width[rows]
        return box_corners(boxes)


def object_steps(frames: Sequence[Frame], classes: Collection[OccupancyClass]) -> ObjectSteps:
    """The table of ``frames``' objects of the given occupancy classes at their ground-truth futures."""
    return _object_table(((frame.objects, truth_futures(frame)) for frame in frames), len(frames), classes)


def braking_reach(speed_mps: np.ndarray | float, deceleration: float) -> np.ndarray:
    """(..., 6) metres travelled by 0.5 .. 3 s braking at ``deceleration`` m/s^2 from ``speed_mps``
    (any shape), standing still once stopped."""
    speed = np.asarray(speed_mps, dtype=np.float64)[..., None]
    times = np.minimum(FUTURE_TIMES, speed / deceleration)
    return speed * times - deceleration * times**2 / 2


def braked_continuation(paths: np.ndarray, deceleration: float) -> np.ndarray:
    """(N, 6, 2) the 6 steps after ``paths`` (N, 6, 2): braking at ``deceleration`` m/s^2 from each
    path's last-step velocity, along that step's heading, until stopped."""
    last_step = paths[:, -1] - paths[:, -2]  # (N, 2) metres in the last step
    length = np.hypot(last_step[:, 0], last_step[:, 1])
    heading = np.divide(last_step, length[:, None], out=np.zeros_like(last_step), where=length[:, None] > 0)
    reach = braking_reach(length / STEP_SECONDS, deceleration)  # (N, 6)
    return paths[:, -1:, :] + reach[:, :, None] * heading[:, None, :]


def continued_futures(futures: ObjectFutures, deceleration: float) -> ObjectFutures:
    """The 6 steps after ``futures``' last: each object braking (:func:`braked_continuation`) from its
    last predicted velocity; known where its last two steps are."""
    known = np.repeat((futures.known[:, -1] & futures.known[:, -2])[:, None], FUTURE_STEPS, axis=1)
    yaw = np.repeat(futures.yaw[:, -1:], FUTURE_STEPS, axis=1)
    return ObjectFutures(braked_continuation(futures.centre, deceleration), yaw, known)


def interpolated_steps(start: np.ndarray, steps: np.ndarray, substeps: int) -> np.ndarray:
    """(N, S * substeps, 2) positions at every ``1 / substeps`` of a step, linear from ``start``
    (N, 2) through ``steps`` (N, S, 2); the last of each ``substeps`` is the step itself."""
    points = np.concatenate([start[:, None, :], steps], axis=1)  # (N, S + 1, 2)
    fraction = np.arange(1, substeps + 1) / substeps  # (substeps,)
    dense = points[:, :-1, None, :] + fraction[None, None, :, None] * (points[:, 1:, None, :] - points[:, :-1, None, :])
    return dense.reshape(len(points), steps.shape[1] * substeps, 2)


def interpolated_futures(start: np.ndarray, futures: ObjectFutures, substeps: int) -> ObjectFutures:
    """``futures`` at every ``1 / substeps`` of a step (:func:`interpolated_steps` from ``start``,
    (N, 2)). A point between two steps is known where both ends are (``start`` always is), and
    heads as the step it leads to."""
    previous_known = np.concatenate([np.ones((len(futures.known), 1), dtype=bool), futures.known[:, :-1]], axis=1)
    known = np.repeat(futures.known & previous_known, substeps, axis=1)
    known[:, substeps - 1 :: substeps] = futures.known
    centre = interpolated_steps(np.asarray(start, dtype=np.float64), futures.centre, substeps)
    return ObjectFutures(centre, np.repeat(futures.yaw, substeps, axis=1), known)


def futures_object_steps(
    objects: PerceivedObjects, futures: ObjectFutures, classes: Collection[OccupancyClass]
) -> ObjectSteps:
    """The table of one frame's objects of these classes at ``futures`` (any number of steps: a
    row's ``waypoint`` is then its step)."""
    return _object_table([(objects, futures)], 1, classes)


def _object_table(
    frames: Iterable[tuple[PerceivedObjects, ObjectFutures]], n_frames: int, classes: Collection[OccupancyClass]
) -> ObjectSteps:
    waypoints, objs, centres, yaws, lengths, widths = [], [], [], [], [], []
    counts: dict[str, bool] = {}  # category -> counted, looked up once per name
    for index, (objects, futures) in enumerate(frames):
        categories = objects.categories
        if not categories:
            continue
        for category in categories:
            if category not in counts:
                counts[category] = occupancy_class(category) in classes
        counted = np.array([counts[c] for c in categories], dtype=bool)
        obj, step = np.nonzero(futures.known & counted[:, None])  # (N, 6) mask
        if obj.size == 0:
            continue
        waypoints.append(index * futures.known.shape[1] + step)
        objs.append(obj)
        centres.append(futures.centre[obj, step])
        yaws.append(futures.yaw[obj, step])
        lengths.append(objects.boxes[obj, 3])
        widths.append(objects.boxes[obj, 4])
    if not waypoints:
        empty, none = np.zeros(0), np.zeros(0, dtype=np.int64)
        return ObjectSteps(none, none, np.zeros((0, 2)), empty, empty, empty, n_frames)
    return ObjectSteps(
        waypoint=np.concatenate(waypoints).astype(np.int64),
        obj=np.concatenate(objs).astype(np.int64),
        centre=np.concatenate(centres),
        yaw=np.concatenate(yaws),
        length=np.concatenate(lengths),
        width=np.concatenate(widths),
        n_frames=n_frames,
    )


def ego_box_corners(positions: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """(W, 4, 2) corners of the axis-aligned ego box at waypoints (W, 2), ego frame metres, grown by
    ``margin_m`` on every side."""
    centre = positions + np.array([0.0, EGO_FORWARD_OFFSET_M])
    half = np.array([EGO_WIDTH_M / 2, EGO_LENGTH_M / 2]) + margin_m
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    return centre[:, None, :] + signs[None] * half


def exact_contacts(positions: np.ndarray, objects: ObjectSteps, margin_m: float = 0.0) -> np.ndarray:
    """Rows of the table (sorted) whose box the ego box (grown by ``margin_m`` on every side)
    touches at its waypoint.

    positions: (W, 2) ego frame metres, one per (frame, step) of the table (``W = n_frames * 6``)."""
    if len(objects) == 0:
        return np.zeros(0, dtype=np.int64)
    ego_position = positions[objects.waypoint] + np.array([0.0, EGO_FORWARD_OFFSET_M])
    # Pre-filter by bounding circles; shapely then decides the few pairs that are close.
    reach = (
        np.hypot(EGO_LENGTH_M + 2 * margin_m, EGO_WIDTH_M + 2 * margin_m) / 2
        + np.hypot(objects.length, objects.width) / 2
    )
    close = np.flatnonzero(np.hypot(*(objects.centre - ego_position).T) <= reach)
    if close.size == 0:
        return close
    ego = shapely.polygons(ego_box_corners(positions[objects.waypoint[close]], margin_m))
    others = shapely.polygons(objects.corners(close))
    return close[shapely.intersects(ego, others)]


def exact_collisions(positions: np.ndarray, objects: ObjectSteps) -> np.ndarray:
    """(W,) bool: does the ego box at each waypoint (W, 2) intersect an object box of its step?"""
    hit = np.zeros(len(positions), dtype=bool)
    hit[objects.waypoint[exact_contacts(positions, objects)]] = True
    return hit
