"""Build Frames by hand with sensible defaults: an ego driving straight ahead at constant speed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gptdriver.frames.roadmap import Lane, RoadMap
from gptdriver.frames.types import (
    FUTURE_STEPS,
    FUTURE_TIMES,
    HISTORY_STEPS,
    STEP_SECONDS,
    Command,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)


def straight_history(speed: float, acceleration: float = 0.0) -> np.ndarray:
    """(5, 2) history of an ego that drove straight along +y, reaching ``speed`` m/s at the origin
    with constant ``acceleration`` m/s^2."""
    times = STEP_SECONDS * np.arange(-HISTORY_STEPS, 1)
    return np.column_stack([np.zeros(HISTORY_STEPS + 1), speed * times + 0.5 * acceleration * times**2])


def straight_road_map(lanes: int = 3, width: float = 4.0, ego_lane: int = 1, length: float = 100.0) -> RoadMap:
    """A straight road along +y of ``lanes`` lanes numbered from the left, from 20 m behind the ego
    to ``length`` ahead, the ego on the centreline of ``ego_lane``; the route is that lane."""
    lanes_ = tuple(
        Lane(f"lane-{k}", np.array([[(k - ego_lane) * width, -20.0], [(k - ego_lane) * width, length]]), width)
        for k in range(lanes)
    )
    return RoadMap(lanes=lanes_, route=(f"lane-{ego_lane}",))


def make_frame(
    token: str = "frame-0",
    scene_id: str = "scene-0",
    speed: float = 10.0,
    future: np.ndarray | None = None,
    command: Command | str | None = None,
    objects: Sequence[dict] = (),
    acceleration: float = 0.0,
    source: str = "test",
    timestamp: float = 0.0,
    road_map: RoadMap | None = None,
) -> Frame:
    """A validated Frame. The ego drives along +y at ``speed``; by default its future continues so.

    Each object is a dict with ``category`` (default ``car``), ``xy`` (current centre), and
    optionally ``velocity`` (m/s, default (0, 0)), ``size`` (length, width; default 4.5 x 1.9),
    ``yaw`` (default pi/2, aligned with the ego), ``future`` (6, 2) ground truth (default: constant
    velocity), ``predicted`` (6, 2) (default: the ground truth) and ``predicted_mask`` (6,).
    ``road_map``: the observation's map (see :func:`straight_road_map`), none by default.
    """
    if future is None:
        future = np.column_stack([np.zeros(FUTURE_STEPS), speed * FUTURE_TIMES + 0.5 * acceleration * FUTURE_TIMES**2])
    future = np.asarray(future, dtype=np.float64)
    if command is None:
        from gptdriver.frames.geometry import command_from_future

        command = command_from_future(future)
    categories, boxes, velocities, gt_futures, predicted, predicted_masks, yaws = [], [], [], [], [], [], []
    for spec in objects:
        xy = np.asarray(spec["xy"], dtype=np.float64)
        velocity = np.asarray(spec.get("velocity", (0.0, 0.0)), dtype=np.float64)
        length, width = spec.get("size", (4.5, 1.9))
        yaw = float(spec.get("yaw", np.pi / 2))
        gt = np.asarray(spec.get("future", xy + velocity * FUTURE_TIMES[:, None]), dtype=np.float64)
        categories.append(spec.get("category", "car"))
        boxes.append([xy[0], xy[1], 0.0, length, width, 1.6, yaw])
        velocities.append(velocity)
        gt_futures.append(gt)
        predicted.append(np.asarray(spec.get("predicted", gt), dtype=np.float64))
        predicted_masks.append(np.asarray(spec.get("predicted_mask", np.ones(FUTURE_STEPS, bool)), dtype=bool))
        yaws.append(np.full(FUTURE_STEPS, yaw))
    n = len(categories)
    observation = Observation(
        token=token,
        scene_id=scene_id,
        source=source,
        timestamp=timestamp,
        ego=EgoState(
            history=straight_history(speed, acceleration),
            velocity=np.array([0.0, speed]),
            acceleration=np.array([0.0, acceleration]),
            yaw_rate=0.0,
            length=4.084,
            width=1.85,
        ),
        objects=PerceivedObjects(
            categories=tuple(categories),
            boxes=np.array(boxes).reshape(n, 7),
            velocities=np.array(velocities).reshape(n, 2),
            predicted_future=np.array(predicted).reshape(n, FUTURE_STEPS, 2),
            predicted_mask=np.array(predicted_masks).reshape(n, FUTURE_STEPS),
        ),
        command=Command(command),
        road_map=road_map,
    )
    truth = GroundTruth(
        future=future,
        future_mask=np.ones(FUTURE_STEPS, dtype=bool),
        object_future=np.array(gt_futures).reshape(n, FUTURE_STEPS, 2),
        object_future_mask=np.ones((n, FUTURE_STEPS), dtype=bool),
        object_future_yaw=np.array(yaws).reshape(n, FUTURE_STEPS),
    )
    return Frame.build(observation, truth)
