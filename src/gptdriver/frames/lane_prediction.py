"""Lane-following predictions: where an object goes if it keeps its speed along the lanes it is in.

Constant velocity sends a car in a roundabout straight off its lane, and says nothing of which way
a car at a junction turns. Here each object moving at least :data:`MIN_SPEED_MPS` that is in a lane
of the Observation's map (the lane test of :func:`~gptdriver.frames.lane_graph.lane_fit`: within half
the lane's width plus 0.5 m, heading within 45 degrees of it) drives on along the lane's centreline
at its current speed, into every successor the map holds: one path per branch, at most
:data:`MAX_PATHS` an object. Past the map's last lane a path goes straight on. Self-reflection
checks these paths beside the Observation's own prediction (:mod:`gptdriver.planners.reflection`);
an object in no lane, or a frame without a map, has none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from gptdriver.frames.lane_graph import CURRENT_LANE_MARGIN_M, lane_fit
from gptdriver.frames.roadmap import Lane, RoadMap, points_along
from gptdriver.frames.types import FUTURE_TIMES, PerceivedObjects

MIN_SPEED_MPS = 1.0  # slower objects keep their own prediction only: a standing car goes nowhere
MAX_PATHS = 6  # branches followed per object (a junction's approach splits three ways)


@dataclass(frozen=True)
class LanePaths:
    """H lane-following predicted paths of the objects of one Observation.

    obj: (H,) the object each path belongs to, among the Observation's objects.
    centre: (H, 6, 2) its positions at 0.5 .. 3 s, ego frame metres.
    """

    obj: np.ndarray
    centre: np.ndarray

    def __len__(self) -> int:
        return len(self.obj)


def lane_following_paths(objects: PerceivedObjects, road_map: RoadMap | None) -> LanePaths:
    """Every object's lane-following paths in ``road_map`` (ego frame), at its current speed."""
    obj: list[int] = []
    centres: list[np.ndarray] = []
    if road_map is not None and road_map.lanes and len(objects):
        lanes = {lane.lane_id: lane for lane in road_map.lanes}
        lines = np.array([shapely.LineString(lane.centreline) for lane in road_map.lanes], dtype=object)
        widths = np.array([lane.width for lane in road_map.lanes])
        speeds = np.hypot(objects.velocities[:, 0], objects.velocities[:, 1])
        for index in np.flatnonzero(speeds >= MIN_SPEED_MPS):
            point = shapely.Point(*objects.boxes[index, :2])
            heading = float(np.arctan2(objects.velocities[index, 1], objects.velocities[index, 0]))
            reach = float(speeds[index] * FUTURE_TIMES[-1])
            distances = shapely.distance(lines, point)
            paths_of_object = 0
            for lane_index in np.flatnonzero(distances <= widths / 2 + CURRENT_LANE_MARGIN_M):
                fit = lane_fit(lines[lane_index], widths[lane_index], float(distances[lane_index]), point, heading)
                if fit is None or fit[1]:  # not its lane, or it has left the lane's end (the next one holds it)
                    continue
                along = float(lines[lane_index].project(point))
                lane = road_map.lanes[lane_index]
                for path in _branches(lane, lanes, along + reach):
                    if paths_of_object == MAX_PATHS:
                        break
                    paths_of_object += 1
                    obj.append(int(index))
                    centres.append(points_along(path, along + speeds[index] * FUTURE_TIMES))
    if not obj:
        return LanePaths(np.zeros(0, dtype=np.int64), np.zeros((0, len(FUTURE_TIMES), 2)))
    return LanePaths(np.array(obj, dtype=np.int64), np.stack(centres))


def _branches(first: Lane, lanes: dict[str, Lane], length_needed: float) -> list[np.ndarray]:
    """The polylines that continue ``first``'s centreline through successors in ``lanes`` until each is
    ``length_needed`` long or runs out of map (a lane is not entered twice on one path)."""
    done: list[np.ndarray] = []
    # (the path's points, the ids that may continue it, its length, the lanes entered on it)
    stack: list[tuple[np.ndarray, tuple[str, ...], float, tuple[str, ...]]] = [
        (first.centreline, first.successors, first.length, ())
    ]
    while stack and len(done) < MAX_PATHS:
        points, nexts, length, seen = stack.pop()
        onward = [s for s in nexts if s in lanes and s not in seen]
        if length >= length_needed or not onward:
            done.append(points)
            continue
        for successor in reversed(onward):
            lane = lanes[successor]
            extra = lane.centreline[1:] if np.allclose(lane.centreline[0], points[-1], atol=1.0) else lane.centreline
            added = _length(np.vstack([points[-1:], extra]))
            stack.append((np.vstack([points, extra]), lane.successors, length + added, (*seen, successor)))
    return done


def _length(points: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def objects_with_paths(objects: PerceivedObjects, paths: LanePaths) -> PerceivedObjects:
    """``objects`` and then one more object per path: its object's box, velocity and category, the
    path as its prediction. Row ``len(objects) + h`` is path ``h``, of object ``paths.obj[h]``."""
    if not len(paths):
        return objects
    return PerceivedObjects(
        categories=objects.categories + tuple(objects.categories[i] for i in paths.obj),
        boxes=np.concatenate([objects.boxes, objects.boxes[paths.obj]]),
        velocities=np.concatenate([objects.velocities, objects.velocities[paths.obj]]),
        predicted_future=np.concatenate([objects.predicted_future, paths.centre]),
        predicted_mask=np.concatenate([objects.predicted_mask, np.ones(paths.centre.shape[:2], dtype=bool)]),
    )
