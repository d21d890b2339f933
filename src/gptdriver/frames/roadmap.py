"""The map a planner may see: the lanes near the ego and the route, in the ego frame at time t.

All geometry is in the ego frame (x right, y forward, metres). A :class:`RoadMap` holds only the
static road and the route chosen from the mission command at time t, never the future, so it
belongs to the :class:`~gptdriver.frames.types.Observation`.

* :class:`Lane`: one lane as a centreline polyline along its driving direction, its width and the
  ids of the lanes that continue it.
* :class:`RoadMap`: the lanes within reach, the **route** (the ego's current lane continued through
  the successors that agree with the command), and what was dropped making it.

Geometry helpers that planners and prompts share live here too: :func:`route_rollout` (constant
speed along the route centreline), :func:`adjacent_lane_offsets` and
:func:`nearest_adjacent_lanes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from gptdriver.errors import FrameError

# Lanes whose centreline at the ego's position turns more than this from the ego's heading are not
# "adjacent" (oncoming or crossing lanes).
ADJACENT_MAX_HEADING_RAD = np.radians(30.0)
ADJACENT_MAX_OFFSET_M = 12.0
_OFFSET_DEDUP_M = 0.5


@dataclass(frozen=True)
class Lane:
    """One lane near the ego.

    lane_id: the source's id (highway-env ``from>to>index``, a CommonRoad lanelet id).
    centreline: (P, 2), P >= 2, points along the driving direction, ego frame, x right, y forward, m.
    width: the lane's mean width, metres.
    successors: ids of the lanes that continue it (they may lie outside the map).
    """

    lane_id: str
    centreline: np.ndarray
    width: float
    successors: tuple[str, ...] = ()

    @property
    def length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.centreline, axis=0), axis=1)))

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """The left and right lane edges, each (P, 2) in the ego frame: the centreline moved half
        the width along its left and right normals."""
        direction = np.gradient(self.centreline, axis=0)
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
        left_normal = np.column_stack([-direction[:, 1], direction[:, 0]])  # CCW of the direction
        half = 0.5 * self.width * left_normal
        return self.centreline + half, self.centreline - half

    def validated(self, token: str, index: int) -> Lane:
        name = f"map.lanes[{index}]"
        if not isinstance(self.lane_id, str) or not self.lane_id:
            raise FrameError(token, f"{name}.lane_id", "must be a non-empty string")
        try:
            centreline = np.asarray(self.centreline, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise FrameError(token, f"{name}.centreline", f"not numeric ({exc})") from None
        if centreline.ndim != 2 or centreline.shape[1] != 2 or len(centreline) < 2:
            raise FrameError(token, f"{name}.centreline", f"shape {centreline.shape}, expected (P, 2) with P >= 2")
        if not np.all(np.isfinite(centreline)):
            raise FrameError(token, f"{name}.centreline", "contains NaN or inf")
        try:
            width = float(self.width)
        except (TypeError, ValueError):
            raise FrameError(token, f"{name}.width", f"not a number: {self.width!r}") from None
        if not np.isfinite(width) or width <= 0:
            raise FrameError(token, f"{name}.width", f"must be positive, got {width}")
        centreline.setflags(write=False)
        lane = Lane(self.lane_id, centreline, width, tuple(str(s) for s in self.successors))
        if lane.length <= 0:
            raise FrameError(token, f"{name}.centreline", "has zero length")
        return lane


@dataclass(frozen=True)
class RoadMap:
    """The lanes near the ego at time t and the route through them.

    lanes: the lanes within the map's radius, each cropped to it.
    route: lane ids in driving order, first the ego's current lane; each next one a successor of the
        one before that agrees with the mission command. Empty when the ego is on no known lane.
    skipped_lanes: lanes dropped for bad geometry (fewer than two points, zero length, not finite).
    route_dead_end: the route stopped at a lane with no successor before it reached 100 m ahead of
        the ego (the end of the source's road network, or a missing link).
    """

    lanes: tuple[Lane, ...]
    route: tuple[str, ...] = ()
    skipped_lanes: int = 0
    route_dead_end: bool = False

    def lane(self, lane_id: str) -> Lane:
        for lane in self.lanes:
            if lane.lane_id == lane_id:
                return lane
        raise KeyError(lane_id)

    def route_centreline(self) -> np.ndarray:
        """(M, 2) the route lanes' centrelines joined end to end, ego frame; (0, 2) without a route."""
        pieces = [self.lane(lane_id).centreline for lane_id in self.route]
        if not pieces:
            return np.zeros((0, 2))
        # A successor starts where its lane ends: drop the repeated joint.
        joined = [pieces[0]] + [
            piece[1:] if np.allclose(piece[0], before[-1], atol=1e-6) else piece
            for before, piece in zip(pieces, pieces[1:])
        ]
        return np.concatenate(joined)

    def validated(self, token: str) -> RoadMap:
        lanes = tuple(lane.validated(token, i) for i, lane in enumerate(self.lanes))
        ids = [lane.lane_id for lane in lanes]
        if len(set(ids)) != len(ids):
            raise FrameError(token, "map.lanes", "lane ids must be unique")
        route = tuple(str(r) for r in self.route)
        unknown = [r for r in route if r not in ids]
        if unknown:
            raise FrameError(token, "map.route", f"names lanes not in the map: {unknown[:3]}")
        if int(self.skipped_lanes) < 0:
            raise FrameError(token, "map.skipped_lanes", f"must be >= 0, got {self.skipped_lanes}")
        return RoadMap(lanes, route, int(self.skipped_lanes), bool(self.route_dead_end))


def route_rollout(road_map: RoadMap, speed: float, times: np.ndarray) -> np.ndarray | None:
    """Positions (T, 2), ego frame, reached at ``times`` (T,) seconds driving at ``speed`` m/s along
    the route centreline from the ego's nearest point on its current lane; None without a route.

    Past the route's end the path goes straight on along its last segment.
    """
    if not road_map.route:
        return None
    first = shapely.LineString(road_map.lane(road_map.route[0]).centreline)
    start = first.project(shapely.Point(0.0, 0.0))  # arc length of the ego on its lane
    distances = start + max(float(speed), 0.0) * np.asarray(times, dtype=np.float64)
    return points_along(road_map.route_centreline(), distances)


def points_along(path: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(T, 2) the points ``distances`` (T,) metres along the polyline ``path`` (P, 2) from its start,
    straight on along its last segment past its end."""
    line = shapely.LineString(path)
    inside = np.minimum(distances, line.length)
    points = shapely.get_coordinates(shapely.line_interpolate_point(line, inside))
    beyond = distances - inside
    if np.any(beyond > 0):
        last = path[-1] - path[-2]
        points = points + beyond[:, None] * (last / np.linalg.norm(last))[None, :]
    return points


def adjacent_lane_offsets(road_map: RoadMap) -> np.ndarray:
    """Lateral offsets (K,) in metres, ego frame (negative = left), of the centrelines of the lanes
    beside the ego that run its way: the nearest point of each lane not on the route, where the lane
    there heads within 30 degrees of the ego and lies within 12 m. Sorted left to right, lanes
    closer than 0.5 m to one already listed (a lane cut in two by a node) counted once."""
    on_route = set(road_map.route)
    offsets: list[float] = []
    origin = shapely.Point(0.0, 0.0)
    for lane in road_map.lanes:
        if lane.lane_id in on_route:
            continue
        line = shapely.LineString(lane.centreline)
        along = line.project(origin)
        if along <= 0.0 or along >= line.length:
            continue  # the lane begins ahead of the ego or ended behind it
        point = np.asarray(line.interpolate(along).coords[0])
        ahead = np.asarray(line.interpolate(min(along + 1.0, line.length)).coords[0])
        behind = np.asarray(line.interpolate(max(along - 1.0, 0.0)).coords[0])
        direction = ahead - behind
        if np.arctan2(abs(direction[0]), direction[1]) > ADJACENT_MAX_HEADING_RAD:
            continue
        if abs(point[0]) <= ADJACENT_MAX_OFFSET_M:
            offsets.append(float(point[0]))
    unique: list[float] = []
    for offset in sorted(offsets):
        if not unique or offset - unique[-1] > _OFFSET_DEDUP_M:
            unique.append(offset)
    return np.array(unique)


def nearest_adjacent_lanes(road_map: RoadMap) -> tuple[float | None, float | None]:
    """The offsets (metres, ego frame) of the nearest adjacent lane to the left (negative) and to
    the right (positive), each None where there is none (see :func:`adjacent_lane_offsets`)."""
    offsets = adjacent_lane_offsets(road_map)
    left, right = offsets[offsets < 0], offsets[offsets > 0]
    return (float(left.max()) if left.size else None, float(right.min()) if right.size else None)


def follow_route(trajectory: np.ndarray, road_map: RoadMap | None) -> np.ndarray | None:
    """The plan moved onto the route centreline where it means to stay in the route's lane.

    trajectory: (T, 2) ego frame, x right, y forward, metres. Each waypoint is projected on the
    route centreline; where every waypoint lies within half the current lane's width of it, the
    result (T, 2) is the centreline point at each waypoint's arc length (the plan's progress, the
    lane's shape; arc lengths never go backwards). None where the plan leaves the lane (a lane
    change, a turn off the route) or there is no route: then the plan is driven as it is.
    """
    if road_map is None or not road_map.route:
        return None
    centreline = road_map.route_centreline()
    path = shapely.LineString(centreline)
    waypoints = shapely.points(np.asarray(trajectory, dtype=np.float64))
    if np.max(shapely.distance(path, waypoints)) > 0.5 * road_map.lane(road_map.route[0]).width:
        return None
    progress = np.maximum.accumulate(shapely.line_locate_point(path, waypoints))
    return shapely.get_coordinates(shapely.line_interpolate_point(path, progress))
