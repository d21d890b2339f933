"""Fixed-size feature vectors from Observations, for the learned baselines.

Three blocks, all in the ego frame at time t (x right, y forward, metres, seconds):

* :func:`ego_features` (N, EGO_FEATURES): AD-MLP's ego status. The past positions, velocity,
  acceleration, yaw rate, CAN speed and steering curvature (0 plus a presence flag where the source
  has no CAN bus) and the one-hot mission command.
* :func:`object_features` (N, K, OBJECT_FEATURES): the K perceived objects nearest the ego, nearest
  first, each with its position, velocity, size, heading, occupancy class and *predicted* future
  (zeroed where the prediction mask is False, with the mask alongside); rows beyond the number of
  objects are all zero, their presence flag included.
* :func:`route_features` (N, ROUTE_FEATURES): the map's route as the lane-following rollout (6
  waypoints at the current speed along the route centreline; the constant-velocity rollout, with
  the route's presence flag off, where the frame has no map or route) and the offsets of the
  nearest lanes to the left and right, each with a presence flag (zero where there is none).

Only Observations come in, so no ground truth can leak into a feature.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gptdriver.frames.categories import OccupancyClass, occupancy_class
from gptdriver.frames.roadmap import nearest_adjacent_lanes, route_rollout
from gptdriver.frames.types import FUTURE_STEPS, FUTURE_TIMES, HISTORY_STEPS, Command, Observation

_COMMANDS = len(Command)
_CLASSES = list(OccupancyClass)

# The ego-status columns, group by group in order: history (past rows only; the last row is
# always the origin), velocity, acceleration, yaw rate, CAN speed + flag, steering curvature +
# flag, command one-hot.
EGO_FEATURE_GROUPS = {
    "history": 2 * HISTORY_STEPS,
    "velocity": 2,
    "acceleration": 2,
    "yaw_rate": 1,
    "can_speed": 2,
    "steering": 2,
    "command": _COMMANDS,
}
EGO_FEATURES = sum(EGO_FEATURE_GROUPS.values())
# position, velocity, length + width, cos/sin yaw, class one-hot, predicted future, its mask, present.
OBJECT_FEATURES = 2 + 2 + 2 + 2 + len(_CLASSES) + 2 * FUTURE_STEPS + FUTURE_STEPS + 1
# rollout + flag, nearest left lane offset + flag, nearest right lane offset + flag.
ROUTE_FEATURES = 2 * FUTURE_STEPS + 1 + 2 + 2


def ego_features(observations: Sequence[Observation]) -> np.ndarray:
    """(N, EGO_FEATURES) float32 ego-status features, one row per observation."""
    rows = np.zeros((len(observations), EGO_FEATURES), dtype=np.float32)
    for row, observation in zip(rows, observations):
        ego = observation.ego
        can_speed, curvature = ego.can_speed, ego.steering_curvature
        row[:] = np.concatenate(
            [
                ego.history[:HISTORY_STEPS].ravel(),
                ego.velocity,
                ego.acceleration,
                [ego.yaw_rate],
                [0.0 if can_speed is None else can_speed, can_speed is not None],
                [0.0 if curvature is None else curvature, curvature is not None],
                np.eye(_COMMANDS)[observation.command.one_hot_index],
            ]
        )
    return rows


def object_features(observations: Sequence[Observation], k: int) -> np.ndarray:
    """(N, k, OBJECT_FEATURES) float32 features of the k nearest objects, nearest first, zero-padded."""
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    features = np.zeros((len(observations), k, OBJECT_FEATURES), dtype=np.float32)
    for frame_features, observation in zip(features, observations):
        objects = observation.objects
        if len(objects) == 0 or k == 0:
            continue
        boxes = objects.boxes
        nearest = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[:k]
        mask = objects.predicted_mask[nearest]  # (n, 6)
        predicted = np.where(mask[:, :, None], objects.predicted_future[nearest], 0.0)  # (n, 6, 2)
        yaw = boxes[nearest, 6]
        classes = np.array([_CLASSES.index(occupancy_class(objects.categories[i])) for i in nearest])
        frame_features[: len(nearest)] = np.concatenate(
            [
                boxes[nearest, 0:2],
                objects.velocities[nearest],
                boxes[nearest, 3:5],
                np.stack([np.cos(yaw), np.sin(yaw)], axis=1),
                np.eye(len(_CLASSES))[classes],
                predicted.reshape(len(nearest), -1),
                mask,
                np.ones((len(nearest), 1)),
            ],
            axis=1,
        )
    return features


def route_features(observations: Sequence[Observation]) -> np.ndarray:
    """(N, ROUTE_FEATURES) float32 route features, one row per observation."""
    rows = np.zeros((len(observations), ROUTE_FEATURES), dtype=np.float32)
    for row, observation in zip(rows, observations):
        road_map = observation.road_map
        velocity = np.asarray(observation.ego.velocity)
        rollout = None if road_map is None else route_rollout(road_map, float(np.hypot(*velocity)), FUTURE_TIMES)
        row[: 2 * FUTURE_STEPS] = (velocity[None, :] * FUTURE_TIMES[:, None] if rollout is None else rollout).ravel()
        row[2 * FUTURE_STEPS] = rollout is not None
        if road_map is None:
            continue
        left, right = nearest_adjacent_lanes(road_map)
        base = 2 * FUTURE_STEPS + 1
        if left is not None:
            row[base : base + 2] = (left, 1.0)
        if right is not None:
            row[base + 2 : base + 4] = (right, 1.0)
    return rows
