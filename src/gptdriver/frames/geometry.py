"""Coordinate transforms into the ego frame, and the nuScenes-style mission command.

World frames here are right-handed with y up (x east, y north), headings counter-clockwise from +x.
Sources whose world has y pointing down (highway-env's screen-like frame) flip y and negate their
headings first (:func:`y_down_to_y_up`).

The ego frame at time t has its origin at the ego position, y along the ego heading and x to the
right of it, so a point ahead-left of the ego has x < 0, y > 0.
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.types import Command

# nuScenes / VAD: a final lateral offset of at least 2 m is a turn command.
COMMAND_LATERAL_THRESHOLD_M = 2.0


def y_down_to_y_up(points: np.ndarray, headings: np.ndarray | float | None = None):
    """Flip a y-down world into a y-up one. points: (..., 2); headings in radians.

    Returns the flipped points, and the flipped headings when given.
    """
    flipped = np.asarray(points, dtype=np.float64) * np.array([1.0, -1.0])
    if headings is None:
        return flipped
    return flipped, -np.asarray(headings, dtype=np.float64)


def world_to_ego(points: np.ndarray, ego_position: np.ndarray, ego_heading: float) -> np.ndarray:
    """Map world points (..., 2), y-up, into the ego frame (x right, y forward).

    ego_position: (2,) world position of the ego; ego_heading: its heading, CCW from world +x.
    """
    offset = np.asarray(points, dtype=np.float64) - np.asarray(ego_position, dtype=np.float64)
    forward = np.array([np.cos(ego_heading), np.sin(ego_heading)])
    right = np.array([np.sin(ego_heading), -np.cos(ego_heading)])
    return np.stack([offset @ right, offset @ forward], axis=-1)


def world_vectors_to_ego(vectors: np.ndarray, ego_heading: float) -> np.ndarray:
    """Rotate world vectors (..., 2), e.g. velocities, into the ego frame (no translation)."""
    return world_to_ego(vectors, np.zeros(2), ego_heading)


def world_heading_to_ego(headings: np.ndarray | float, ego_heading: float) -> np.ndarray:
    """A world heading (CCW from world +x) as a heading CCW from the ego frame's +x (its right).

    The ego frame's +x axis points at world angle ego_heading - pi/2, so a vehicle aligned with the
    ego gets pi/2. The result is wrapped to [-pi, pi).
    """
    return wrap_angle(np.asarray(headings, dtype=np.float64) - ego_heading + np.pi / 2)


def wrap_angle(angles):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angles, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def command_from_future(future: np.ndarray, mask: np.ndarray | None = None) -> Command:
    """The mission command as nuScenes derives it from the ego's future (6, 2), ego frame.

    The last valid waypoint's lateral offset x >= 2 m is RIGHT, <= -2 m is LEFT, else FORWARD.
    """
    future = np.asarray(future, dtype=np.float64)
    if mask is not None:
        valid = np.flatnonzero(np.asarray(mask, dtype=bool))
        if valid.size == 0:
            return Command.FORWARD
        future = future[: valid[-1] + 1]
    lateral = future[-1, 0]
    if lateral >= COMMAND_LATERAL_THRESHOLD_M:
        return Command.RIGHT
    if lateral <= -COMMAND_LATERAL_THRESHOLD_M:
        return Command.LEFT
    return Command.FORWARD


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of boxes (N, 7) [x, y, z, length, width, height, yaw] as (N, 4, 2).

    Length lies along the heading. Corners run front-left, front-right, rear-right, rear-left
    (counter-clockwise is not promised; callers that need orientation check it).
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    centre, length, width, yaw = boxes[:, :2], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    along = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1) * (length / 2)[:, None]
    across = np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1) * (width / 2)[:, None]
    return np.stack(
        [centre + along + across, centre + along - across, centre - along - across, centre - along + across],
        axis=1,
    )


def l2_per_step(trajectories: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(F, 6) Euclidean distance between planned and human waypoints, both (F, 6, 2) metres.

    The L2 of the evaluation (:mod:`gptdriver.evaluation.metrics`) and of training's validation."""
    return np.linalg.norm(np.asarray(trajectories, dtype=np.float64) - np.asarray(truth, dtype=np.float64), axis=-1)
