"""A source's whole road network in its world frame, and the ego-frame :class:`RoadMap` cut from it.

Sources (highway-env's road network, a CommonRoad lanelet network) turn their lanes into a
:class:`LaneGraph` once per scene: world centrelines (y-up, metres), widths and successor links.
:func:`road_map_at` then makes the map a planner sees at one moment: the lanes within
``MAP_RADIUS_M`` of the ego, moved into the ego frame, cropped and simplified, and the route from the
ego's current lane through the successors that agree with the mission command.

Bad geometry never raises: a lane with fewer than two points, zero length or non-finite values is
left out and counted (``LaneGraph.skipped`` when the graph is built, ``RoadMap.skipped_lanes`` per
map).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from gptdriver.frames.geometry import world_to_ego, wrap_angle
from gptdriver.frames.roadmap import Lane, RoadMap
from gptdriver.frames.types import Command

MAP_RADIUS_M = 100.0  # lanes with a point this close to the ego are in its map
ROUTE_LENGTH_M = 100.0  # the route is followed this far ahead of the ego (within the map)
SIMPLIFY_TOLERANCE_M = 0.05  # Douglas-Peucker: a straight lane keeps only its two ends
SUCCESSOR_GAP_M = 1.0  # a lane starting this close to another's end continues it
# A vehicle is on a lane whose centreline passes within half the lane's width plus this margin,
# heading within CURRENT_LANE_MAX_HEADING_RAD of the lane there.
CURRENT_LANE_MARGIN_M = 0.5
CURRENT_LANE_MAX_HEADING_RAD = np.radians(45.0)


@dataclass(frozen=True)
class WorldLane:
    """One lane of a source's network.

    centreline: (P, 2), P >= 2, along the driving direction, y-up world, metres.
    width: mean width, metres. successors: ids of the lanes continuing it.
    """

    lane_id: str
    centreline: np.ndarray
    width: float
    successors: tuple[str, ...]

    @property
    def end_heading(self) -> float:
        """World heading (CCW from +x) of the last segment."""
        dx, dy = self.centreline[-1] - self.centreline[-2]
        return float(np.arctan2(dy, dx))


@dataclass(frozen=True)
class LaneGraph:
    """All the lanes of a scene's road, by id, and how many were dropped for bad geometry."""

    lanes: dict[str, WorldLane]
    skipped: int = 0

    @cached_property
    def _lines(self) -> np.ndarray:
        """(L,) shapely centrelines in the order of ``lanes``, for nearest-lane queries."""
        return np.array([shapely.LineString(lane.centreline) for lane in self.lanes.values()], dtype=object)

    @cached_property
    def _line_of(self) -> dict[str, shapely.LineString]:
        """Lane id -> its shapely centreline (the same objects as ``_lines``)."""
        return dict(zip(self.lanes, self._lines))

    @cached_property
    def _predecessors(self) -> dict[str, tuple[str, ...]]:
        """Lane id -> the ids of the lanes it succeeds, sorted."""
        before: dict[str, list[str]] = {}
        for lane_id, lane in self.lanes.items():
            for successor in lane.successors:
                before.setdefault(successor, []).append(lane_id)
        return {lane_id: tuple(sorted(parents)) for lane_id, parents in before.items()}

    @staticmethod
    def build(lanes: Iterable[tuple[str, np.ndarray, float, Iterable[str] | None]]) -> LaneGraph:
        """A graph from ``(lane_id, centreline (P, 2) y-up world, width, successors)``; where
        successors is None they are found by geometry (lanes starting within 1 m of the end)."""
        kept: dict[str, tuple[np.ndarray, float, tuple[str, ...] | None]] = {}
        skipped = 0
        for lane_id, raw_points, width, successors in lanes:
            points = _clean_polyline(raw_points)
            if points is None or not np.isfinite(width) or width <= 0:
                skipped += 1
                continue
            kept[str(lane_id)] = (points, float(width), None if successors is None else tuple(map(str, successors)))
        starts = {lane_id: points[0] for lane_id, (points, _, _) in kept.items()}
        result = {}
        for lane_id, (points, width, successors) in kept.items():
            if successors is None:
                successors = tuple(
                    other
                    for other, start in starts.items()
                    if other != lane_id and np.linalg.norm(start - points[-1]) <= SUCCESSOR_GAP_M
                )
            result[lane_id] = WorldLane(lane_id, points, width, successors)
        return LaneGraph(result, skipped)


def current_lane(graph: LaneGraph, position: np.ndarray, heading: float) -> str | None:
    """The id of the lane a vehicle at ``position`` (2,) y-up world, heading ``heading`` (CCW from
    +x) is on, found by geometry: of the lanes whose centreline passes within half their width
    (plus 0.5 m) and which head within 45 degrees of the vehicle there, the nearest, a lane the
    vehicle is inside of before one it is at the very end of. None where no lane fits."""
    if not graph.lanes:
        return None
    point = shapely.Point(float(position[0]), float(position[1]))
    lanes = list(graph.lanes.values())
    distances = shapely.distance(graph._lines, point)
    best, best_key = None, None
    for index in np.flatnonzero(distances <= np.array([lane.width for lane in lanes]) / 2 + CURRENT_LANE_MARGIN_M):
        key = lane_fit(graph._lines[index], lanes[index].width, float(distances[index]), point, heading)
        if key is not None and (best_key is None or key < best_key):
            best, best_key = lanes[index].lane_id, key
    return best


def lane_fit(line, width: float, distance: float, point, heading: float) -> tuple[float, bool] | None:
    """(distance, at the very end) of a lane of centreline ``line`` that passes within half its
    width (plus the margin) of ``point``, ``distance`` away, and runs within 45 degrees of
    ``heading`` there; None for any other lane."""
    if distance > width / 2 + CURRENT_LANE_MARGIN_M:
        return None
    along = line.project(point)
    ahead = np.asarray(line.interpolate(min(along + 0.5, line.length)).coords[0])
    behind = np.asarray(line.interpolate(max(along - 0.5, 0.0)).coords[0])
    dx, dy = ahead - behind
    if abs(float(wrap_angle(np.arctan2(dy, dx) - heading))) > CURRENT_LANE_MAX_HEADING_RAD:
        return None
    return distance, along >= line.length - 1e-6


def _sibling_for_command(graph: LaneGraph, lane_id: str, position: np.ndarray, heading: float, command: Command) -> str:
    """Where a junction's connectors leave one lane together, their first metres overlap, and which
    of them is nearest the ego is chance. On such a shared start the ego is on the sibling that the
    command takes; elsewhere on ``lane_id``."""
    parents = graph._predecessors.get(lane_id)
    if not parents:
        return lane_id
    point = shapely.Point(float(position[0]), float(position[1]))
    fitting = [lane_id]
    for sibling in graph.lanes[parents[0]].successors:
        if sibling == lane_id or sibling not in graph.lanes:
            continue
        line = graph._line_of[sibling]
        if lane_fit(line, graph.lanes[sibling].width, float(line.distance(point)), point, heading) is not None:
            fitting.append(sibling)
    return lane_id if len(fitting) == 1 else choose_successor(graph, parents[0], fitting, command)


def _clean_polyline(points) -> np.ndarray | None:
    """(P, 2) float points without repeated neighbours, or None if that leaves no line."""
    try:
        points = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
        return None
    if len(points):
        step = np.linalg.norm(np.diff(points, axis=0), axis=1)
        points = points[np.concatenate([[True], step > 1e-6])]
    return points if len(points) >= 2 else None


def _crop(points: np.ndarray, radius: float) -> np.ndarray | None:
    """The stretch of an ego-frame polyline (P, 2) from its first to its last point within
    ``radius`` of the ego, one point more either side so the crop reaches the circle; None if no
    point is that close."""
    inside = np.flatnonzero(np.hypot(points[:, 0], points[:, 1]) <= radius)
    if inside.size == 0:
        return None
    return points[max(inside[0] - 1, 0) : inside[-1] + 2]


def _simplified(points: np.ndarray) -> np.ndarray:
    return shapely.get_coordinates(shapely.simplify(shapely.LineString(points), SIMPLIFY_TOLERANCE_M))


def _turn(graph: LaneGraph, before: str, after: str) -> float:
    """Heading change (radians, left positive) from the end of one lane to the end of the next."""
    return float(wrap_angle(graph.lanes[after].end_heading - graph.lanes[before].end_heading))


def choose_successor(graph: LaneGraph, lane_id: str, candidates: list[str], command: Command) -> str:
    """The successor agreeing with the command: the most left-turning for LEFT, the most
    right-turning for RIGHT, the straightest for FORWARD (ties: the first id in sorted order)."""
    turns = {c: _turn(graph, lane_id, c) for c in sorted(candidates)}
    if command is Command.LEFT:
        return max(turns, key=lambda c: turns[c])
    if command is Command.RIGHT:
        return min(turns, key=lambda c: turns[c])
    return min(turns, key=lambda c: abs(turns[c]))


def road_map_at(
    graph: LaneGraph,
    ego_position: np.ndarray,
    ego_heading: float,
    current_lane: str | None,
    command: Command,
    radius: float = MAP_RADIUS_M,
) -> RoadMap:
    """The ego-frame map at one moment.

    ego_position: (2,) y-up world; ego_heading: CCW from world +x; current_lane: the id of the lane
    the ego is on (None or unknown: no route). On the shared start of a junction's connectors the
    route begins on the one the command takes, whichever of them ``current_lane`` names.
    """
    lanes: dict[str, Lane] = {}
    skipped = graph.skipped
    for lane_id, world in graph.lanes.items():
        cropped = _crop(world_to_ego(world.centreline, ego_position, ego_heading), radius)
        if cropped is None:
            continue
        cropped = _clean_polyline(cropped)
        if cropped is None:
            skipped += 1
            continue
        lanes[lane_id] = Lane(lane_id, _simplified(cropped), world.width, world.successors)

    route: list[str] = []
    dead_end = False
    if current_lane in graph.lanes:
        current_lane = _sibling_for_command(graph, current_lane, ego_position, ego_heading, command)
    if current_lane in lanes:
        route.append(current_lane)
        first = shapely.LineString(lanes[current_lane].centreline)
        ahead = first.length - first.project(shapely.Point(0.0, 0.0))
        while ahead < ROUTE_LENGTH_M:
            last = route[-1]
            successors = [s for s in graph.lanes[last].successors if s in graph.lanes]
            if not successors:
                dead_end = True
                break
            candidates = [s for s in successors if s in lanes and s not in route]
            if not candidates:
                break  # the road goes on beyond the map (or loops back into the route)
            route.append(choose_successor(graph, last, candidates, command))
            ahead += lanes[route[-1]].length
    # A dead end is recorded, not skipped: at the edge of a source's network it is the road's end,
    # elsewhere a missing link; either way the route is shorter than a fast ego's 3 s.
    return RoadMap(lanes=tuple(lanes.values()), route=tuple(route), skipped_lanes=skipped, route_dead_end=dead_end)
