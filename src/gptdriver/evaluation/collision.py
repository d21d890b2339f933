"""Which waypoints of a trajectory collide with the other agents' ground-truth future boxes.

Two methods share one object table (:func:`~gptdriver.frames.collision.object_steps`, built from
the objects' ground truth; the box geometry lives in :mod:`gptdriver.frames.collision`, where the
planner's self-reflection uses it on predicted futures):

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

from enum import Enum

import numpy as np

from gptdriver.evaluation.occupancy import grid_collisions
from gptdriver.frames.collision import ObjectSteps, exact_collisions
from gptdriver.frames.types import FUTURE_STEPS


class CollisionMethod(str, Enum):
    GRID = "grid"
    EXACT = "exact"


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
