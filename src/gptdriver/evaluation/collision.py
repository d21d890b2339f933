"""Which waypoints of a trajectory collide with the other agents' ground-truth future boxes.

Two methods share one object table:

* ``grid``: the BEV occupancy grid, cell-exact to VAD's reference (:mod:`.occupancy`); this is what
  published numbers mean.
* ``exact``: box against box with shapely, no grid. The ego box is the same (4.084 m x 1.85 m,
  axis-aligned, centre 0.5 m ahead of the waypoint); touching counts as a collision. It differs from
  the grid by the discretisation (the grid inflates boxes by up to a cell, and its ego cells sit on
  cell boundaries).

Objects: at future step t, every object whose ground truth is known at t (``object_future_mask``)
and whose occupancy class the convention counts, at ``object_future[:, t]`` with heading
``object_future_yaw[:, t]`` and the size of its current box.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
import shapely

from gptdriver.evaluation.occupancy import (
    EGO_FORWARD_OFFSET_M,
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    grid_collisions,
)
from gptdriver.frames.categories import OccupancyClass, occupancy_class
from gptdriver.frames.geometry import box_corners
from gptdriver.frames.types import FUTURE_STEPS, Frame


class CollisionMethod(str, Enum):
    GRID = "grid"
    EXACT = "exact"


@dataclass(frozen=True)
class ObjectSteps:
    """Ground-truth object boxes of many frames, one row per (frame, object, future step) counted.

    waypoint: (M,) index of the (frame, step) pair, ``frame * 6 + step``.
    centre: (M, 2) ego frame metres; yaw: (M,) CCW from +x; length, width: (M,) metres.
    n_frames: how many frames the table covers.
    """

    waypoint: np.ndarray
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
    """The object table of ``frames`` holding objects of the given occupancy classes."""
    waypoints, centres, yaws, lengths, widths = [], [], [], [], []
    counts: dict[str, bool] = {}  # category -> counted, looked up once per name
    for index, frame in enumerate(frames):
        categories = frame.objects.categories
        if not categories:
            continue
        for category in categories:
            if category not in counts:
                counts[category] = occupancy_class(category) in classes
        counted = np.array([counts[c] for c in categories], dtype=bool)
        mask = frame.truth.object_future_mask & counted[:, None]  # (N, 6)
        obj, step = np.nonzero(mask)
        if obj.size == 0:
            continue
        waypoints.append(index * FUTURE_STEPS + step)
        centres.append(frame.truth.object_future[obj, step])
        yaws.append(frame.truth.object_future_yaw[obj, step])
        lengths.append(frame.objects.boxes[obj, 3])
        widths.append(frame.objects.boxes[obj, 4])
    if not waypoints:
        empty = np.zeros(0)
        return ObjectSteps(np.zeros(0, dtype=np.int64), np.zeros((0, 2)), empty, empty, empty, len(frames))
    return ObjectSteps(
        waypoint=np.concatenate(waypoints).astype(np.int64),
        centre=np.concatenate(centres),
        yaw=np.concatenate(yaws),
        length=np.concatenate(lengths),
        width=np.concatenate(widths),
        n_frames=len(frames),
    )


def _ego_box_corners(positions: np.ndarray) -> np.ndarray:
    """(W, 4, 2) corners of the axis-aligned ego box at waypoints (W, 2)."""
    centre = positions + np.array([0.0, EGO_FORWARD_OFFSET_M])
    half = np.array([EGO_WIDTH_M / 2, EGO_LENGTH_M / 2])
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    return centre[:, None, :] + signs[None] * half


def exact_collisions(positions: np.ndarray, objects: ObjectSteps) -> np.ndarray:
    """(W,) bool: does the ego box at each waypoint (W, 2) intersect an object box of its step?"""
    hit = np.zeros(len(positions), dtype=bool)
    if len(objects) == 0:
        return hit
    ego_position = positions[objects.waypoint] + np.array([0.0, EGO_FORWARD_OFFSET_M])
    # Pre-filter by bounding circles; shapely then decides the few pairs that are close.
    reach = np.hypot(EGO_LENGTH_M, EGO_WIDTH_M) / 2 + np.hypot(objects.length, objects.width) / 2
    close = np.flatnonzero(np.hypot(*(objects.centre - ego_position).T) <= reach)
    if close.size == 0:
        return hit
    ego = shapely.polygons(_ego_box_corners(positions[objects.waypoint[close]]))
    others = shapely.polygons(objects.corners(close))
    touched = shapely.intersects(ego, others)
    hit[objects.waypoint[close[touched]]] = True
    return hit


def trajectory_collisions(trajectories: np.ndarray, objects: ObjectSteps, method: CollisionMethod | str) -> np.ndarray:
    """(F, 6) bool: per frame and future step, does the ego box at the trajectory's waypoint collide?

    trajectories: (F, 6, 2) ego frame metres, frames in the order of the object table.
    """
    method = CollisionMethod(method)
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.shape[0] != objects.n_frames:
        raise ValueError(f"{trajectories.shape[0]} trajectories for an object table of {objects.n_frames} frames")
    positions = trajectories.reshape(-1, 2)
    if method is CollisionMethod.GRID:
        hit = grid_collisions(positions, objects.waypoint, objects.centre, objects.yaw, objects.length, objects.width)
    else:
        hit = exact_collisions(positions, objects)
    return hit.reshape(trajectories.shape[0], FUTURE_STEPS)
