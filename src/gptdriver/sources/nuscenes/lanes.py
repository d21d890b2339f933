"""The nuScenes map expansion as a :class:`~gptdriver.frames.lane_graph.LaneGraph`, through the devkit.

The map expansion (``maps/expansion/<location>.json``, read by the devkit's ``NuScenesMap``) holds
every lane and lane connector (the lanes through junctions) as arcline paths, their polygons and
their connectivity. Per scene, the lanes and lane connectors whose polygons meet the box round the
scene's ego poses (widened by the map radius) are taken with ``get_records_in_patch``, their
successors from ``get_outgoing_lane_ids`` added so a route may leave the box, and each one becomes a
world lane:

* centreline: the arcline paths discretized every 0.5 m (``arcline_path_utils.discretize_lane``),
  global x east, y north, metres (y up, as :class:`LaneGraph` expects);
* width: the lane polygon's area over the centreline's length (the map stores no width);
* successors: the outgoing lanes of its connectivity record (found by geometry where it has none).

Every frame's map is then cut from the scene's graph by :func:`~gptdriver.frames.lane_graph.road_map_at`,
as for the other sources. Taking the scene's box once is only a faster query: the box holds every
lane within the map radius of each of the scene's poses, so each frame's map is the one the whole
city map gives. A lane or connector whose geometry is bad (no arcline path, zero length, a path the
devkit cannot discretize, no usable polygon, a link to a lane the map lacks) is skipped and counted
(``LaneGraph.skipped``); a record whose polygon cannot be built cannot be placed either, so every
scene of its city counts it.

The devkit is passed in or imported when a map is opened; this module imports none at import time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import shapely.errors

from gptdriver.errors import GptDriverError
from gptdriver.frames.lane_graph import MAP_RADIUS_M, LaneGraph

DISCRETIZE_RESOLUTION_M = 0.5  # the devkit's own choice in get_closest_lane
LANE_LAYERS = ("lane", "lane_connector")
# What a malformed record raises in the devkit: a missing node or key, a polygon of too few nodes.
_BAD_RECORD = (KeyError, TypeError, ValueError, IndexError, shapely.errors.ShapelyError)
MAP_EXPANSION_HINT = "download the nuScenes map expansion (v1.3) and unpack it into DATAROOT/maps/expansion/"


def expansion_path(dataroot: str | Path, location: str) -> Path:
    """Where the devkit reads the map expansion of ``location`` (e.g. boston-seaport)."""
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


def require_expansion(dataroot: str | Path, location: str) -> Path:
    """The map expansion file of ``location``; a GptDriverError naming the path where it is missing."""
    path = expansion_path(dataroot, location)
    if not path.is_file():
        raise GptDriverError(
            f"{path}: no such file; --maps needs the map expansion of {location}: {MAP_EXPANSION_HINT}"
        )
    return path


def _map_class():
    """The devkit's ``NuScenesMap``.

    nuscenes-devkit 1.1.x (the last release that allows shapely 2.2 and numpy 2; 1.2 pins
    shapely<2.1) sets matplotlib's style ``seaborn-whitegrid`` when map_api is imported, a name
    matplotlib 3.8 renamed to ``seaborn-v0_8-whitegrid``: the old name is registered first, or the
    import fails.
    """
    import matplotlib.style

    renamed = matplotlib.style.library.get("seaborn-v0_8-whitegrid")
    if renamed is not None:
        matplotlib.style.library.setdefault("seaborn-whitegrid", renamed)
    from nuscenes.map_expansion.map_api import NuScenesMap

    return NuScenesMap


def open_map(dataroot: str | Path, location: str):
    """The devkit's ``NuScenesMap`` of ``location``; a missing or unreadable file is a GptDriverError."""
    map_class = _map_class()
    path = require_expansion(dataroot, location)
    try:
        return map_class(dataroot=str(dataroot), map_name=location)
    # The devkit raises a bare Exception for an outdated map version and KeyError for a missing table.
    except Exception as exc:  # noqa: BLE001
        raise GptDriverError(f"{path}: cannot load the map expansion ({type(exc).__name__}: {exc})") from None


def _record(nusc_map, token: str) -> dict | None:
    for layer in LANE_LAYERS:
        try:
            return nusc_map.get(layer, token)
        except KeyError:
            continue
    return None


def _outgoing(nusc_map, token: str) -> list[str] | None:
    """The lanes continuing ``token``; None where the map has no connectivity record for it."""
    try:
        return [str(s) for s in nusc_map.get_outgoing_lane_ids(token)]
    except (ValueError, KeyError, TypeError):
        return None


def _centreline(nusc_map, token: str) -> np.ndarray:
    """(P, 2) global x-y points along the lane every 0.5 m; (0, 2) where the devkit cannot discretize it."""
    try:
        poses = nusc_map.discretize_lanes([token], DISCRETIZE_RESOLUTION_M)[token]
        return np.asarray(poses, dtype=np.float64).reshape(-1, 3)[:, :2]
    # Malformed arcline paths: missing keys, a zero radius on an arc, segments that are not numbers.
    except (KeyError, TypeError, ValueError, IndexError, ZeroDivisionError, AssertionError):
        return np.zeros((0, 2))


def _width(nusc_map, record: dict, centreline: np.ndarray) -> float:
    """The lane polygon's area over the centreline's length, metres; 0 where either is unusable."""
    if len(centreline) < 2:
        return 0.0
    length = float(np.sum(np.linalg.norm(np.diff(centreline, axis=0), axis=1)))
    try:
        area = float(nusc_map.extract_polygon(record["polygon_token"]).area)
    except _BAD_RECORD:
        return 0.0
    return area / length if length > 0 else 0.0


def _entries(nusc_map, tokens: list[str], successors: dict[str, list[str] | None]) -> Iterator[tuple]:
    for token in tokens:
        record = _record(nusc_map, token)
        centreline = _centreline(nusc_map, token) if record is not None else np.zeros((0, 2))
        width = _width(nusc_map, record, centreline) if record is not None else 0.0
        yield token, centreline, width, successors[token]  # LaneGraph.build counts the bad ones


def _tokens_in_patch(nusc_map, patch: tuple[float, float, float, float]) -> tuple[list[str], int]:
    """The lanes and lane connectors whose polygons meet ``patch`` (x_min, y_min, x_max, y_max), and
    how many records could not be tested (a bad polygon). Record by record, as the devkit's
    ``get_records_in_patch`` does, so one bad record is counted rather than failing the query."""
    tokens, bad = [], 0
    for layer in LANE_LAYERS:
        for record in getattr(nusc_map, layer):
            try:
                if nusc_map.is_record_in_patch(layer, record["token"], patch, mode="intersect"):
                    tokens.append(str(record["token"]))
            except _BAD_RECORD:
                bad += 1
    return tokens, bad


def scene_lane_graph(nusc_map, positions: np.ndarray, radius: float = MAP_RADIUS_M) -> LaneGraph:
    """The lanes and lane connectors within ``radius`` of a scene's ego ``positions`` (N, 2), global x-y
    metres, and the lanes continuing them."""
    low, high = positions.min(axis=0) - radius, positions.max(axis=0) + radius
    tokens, bad = _tokens_in_patch(nusc_map, (float(low[0]), float(low[1]), float(high[0]), float(high[1])))
    successors = {token: _outgoing(nusc_map, token) for token in tokens}
    beyond = sorted({s for following in successors.values() for s in following or ()} - set(tokens))
    successors.update({token: _outgoing(nusc_map, token) for token in beyond})
    graph = LaneGraph.build(_entries(nusc_map, tokens + beyond, successors))
    return dataclasses.replace(graph, skipped=graph.skipped + bad)
