"""Read CommonRoad scenario files (``.xml`` or ``.xml.gz``) into dense per-vehicle arrays.

commonroad-io parses the file; this module keeps only what frames need: for every dynamic obstacle
with a recorded trajectory, its size, category and its states on the scenario's time grid. Files
whose obstacles carry set-based predictions only (``*_S-1.xml``) have no trajectories and give an
empty :class:`RecordedScenario`.

World coordinates are CommonRoad's: x east, y north (y up, right-handed), headings counter-clockwise
from +x, as :mod:`gptdriver.frames.geometry` expects.
"""

from __future__ import annotations

import gzip
import io
import logging
import re
import tempfile
import xml.etree.ElementTree as ElementTree
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.lane_graph import LaneGraph

SUFFIXES = (".xml", ".xml.gz")

# CommonRoad obstacle types -> gptdriver categories; other types (buildings, road boundaries,
# unknown) are not traffic and are dropped.
CATEGORY_OF_TYPE = {
    "car": "car",
    "taxi": "car",
    "priorityVehicle": "car",
    "parkedVehicle": "car",
    "truck": "truck",
    "bus": "bus",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
    "pedestrian": "pedestrian",
}


@dataclass(frozen=True)
class RecordedScenario:
    """The recorded traffic of one scenario file, on its own time grid.

    scenario_id: CommonRoad's benchmark id, e.g. ``USA_US101-10_1_T-1``.
    map_id: the map part of it, e.g. ``USA_US101-10``; files of one map id hold the same traffic.
    dt: seconds per time step.
    first_step: time step of column 0.
    vehicle_ids: (M,) obstacle ids.
    categories: M category names (see :data:`CATEGORY_OF_TYPE`).
    lengths, widths: (M,) metres.
    positions: (M, T, 2) world x, y in metres (y up), NaN where the vehicle is not recorded.
    headings: (M, T) radians CCW from +x, unwrapped along each track, NaN where not recorded.
    speeds: (M, T) m/s, NaN where not recorded.
    present: (M, T) bool, True where the vehicle is recorded.
    obstacles_without_trajectory: dynamic obstacles skipped for lack of a recorded trajectory.
    lane_graph: the scenario's lanelet network (None: no lanelets in the file).
    """

    path: Path
    scenario_id: str
    map_id: str
    dt: float
    first_step: int
    vehicle_ids: np.ndarray
    categories: tuple[str, ...]
    lengths: np.ndarray
    widths: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    present: np.ndarray
    obstacles_without_trajectory: int = 0
    lane_graph: LaneGraph | None = None

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.vehicle_ids)


def natural_key(path: str | Path) -> list:
    """Sort ``...-2_1`` before ``...-10_1``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]


def is_scenario_file(path: Path) -> bool:
    return path.name.endswith(SUFFIXES)


def find_scenario_files(paths: list[Path]) -> list[Path]:
    """The scenario files named by ``paths`` (files, or directories searched recursively), sorted."""
    if not paths:
        raise GptDriverError("name at least one CommonRoad file or directory")
    found: list[Path] = []
    for path in paths:
        if not path.exists():
            raise GptDriverError(f"{path}: no such file or directory")
        if path.is_dir():
            inside = [p for p in path.rglob("*") if p.is_file() and is_scenario_file(p)]
            if not inside:
                raise GptDriverError(f"{path}: no CommonRoad files (*.xml, *.xml.gz) in this directory")
            found.extend(inside)
        elif is_scenario_file(path):
            found.append(path)
        else:
            raise GptDriverError(f"{path}: not a CommonRoad file (expected a .xml or .xml.gz scenario)")
    return sorted(set(found), key=natural_key)


def _xml_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
        if path.name.endswith(".gz"):
            data = gzip.decompress(data)
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:  # BadGzipFile is an OSError: test it first
        raise GptDriverError(f"{path}: not a valid gzip file ({exc})") from None
    except OSError as exc:
        raise GptDriverError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return data


def _check_root(path: Path, data: bytes) -> None:
    """Refuse anything whose root element is not ``<commonRoad>`` before commonroad-io sees it."""
    try:
        _, root = next(ElementTree.iterparse(io.BytesIO(data), events=("start",)))
    except (ElementTree.ParseError, StopIteration) as exc:
        raise GptDriverError(f"{path}: not a CommonRoad file (not XML: {exc})") from None
    if root.tag != "commonRoad":
        raise GptDriverError(f"{path}: not a CommonRoad file (root element <{root.tag}>, expected <commonRoad>)")


def _open_scenario(path: Path):
    """commonroad-io's Scenario for a file. The reader takes file names only: gzip goes through a temp file."""
    # Old-format files make commonroad-io log a deprecation message per element.
    logging.getLogger("commonroad").setLevel(logging.ERROR)
    from commonroad.common.file_reader import CommonRoadFileReader

    data = _xml_bytes(path)
    _check_root(path, data)
    with tempfile.NamedTemporaryFile(suffix=".xml") as plain:
        plain.write(data)
        plain.flush()
        try:
            scenario, _ = CommonRoadFileReader(plain.name).open()
        except Exception as exc:  # commonroad-io raises assertions, KeyErrors, ... for malformed files
            raise GptDriverError(f"{path}: not a readable CommonRoad scenario ({type(exc).__name__}: {exc})") from None
    return scenario


def _size(shape) -> tuple[float, float] | None:
    """(length, width) of a rectangle or circle shape; None for other shapes."""
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    return None


def read_scenario(path: str | Path) -> RecordedScenario:
    """Read one scenario file. Raises GptDriverError for a missing, non-CommonRoad or malformed file."""
    path = Path(path)
    scenario = _open_scenario(path)
    sid = scenario.scenario_id
    map_id = f"{sid.country_id}_{sid.map_name}-{sid.map_id}"

    tracks = []  # (obstacle id, category, length, width, states)
    skipped = 0
    for obstacle in scenario.dynamic_obstacles:
        category = CATEGORY_OF_TYPE.get(obstacle.obstacle_type.value)
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        size = _size(obstacle.obstacle_shape)
        if category is None or size is None:
            continue
        if trajectory is None:
            skipped += 1
            continue
        tracks.append((obstacle.obstacle_id, category, *size, [obstacle.initial_state, *trajectory.state_list]))

    steps = [state.time_step for *_, states in tracks for state in states]
    first = min(steps, default=0)
    n_steps = max(steps, default=-1) - first + 1
    m = len(tracks)
    positions = np.full((m, n_steps, 2), np.nan)
    headings = np.full((m, n_steps), np.nan)
    speeds = np.full((m, n_steps), np.nan)
    for row, (obstacle_id, _, _, _, states) in enumerate(tracks):
        try:
            columns = np.array([state.time_step for state in states]) - first
            positions[row, columns] = [state.position for state in states]
            headings[row, columns] = [state.orientation for state in states]
            speeds[row, columns] = [state.velocity for state in states]
        except (AttributeError, TypeError, ValueError) as exc:
            raise GptDriverError(
                f"{path}: obstacle {obstacle_id}: states need a position, orientation and velocity ({exc})"
            ) from None
    present = ~np.isnan(headings)
    for row in range(m):
        headings[row, present[row]] = np.unwrap(headings[row, present[row]])

    return RecordedScenario(
        path=path,
        scenario_id=str(sid),
        map_id=map_id,
        dt=float(scenario.dt),
        first_step=int(first),
        vehicle_ids=np.array([t[0] for t in tracks], dtype=np.int64),
        categories=tuple(t[1] for t in tracks),
        lengths=np.array([t[2] for t in tracks], dtype=np.float64),
        widths=np.array([t[3] for t in tracks], dtype=np.float64),
        positions=positions,
        headings=headings,
        speeds=speeds,
        present=present,
        obstacles_without_trajectory=skipped,
        lane_graph=_lane_graph(scenario),
    )


def _lane_graph(scenario) -> LaneGraph | None:
    from gptdriver.sources.commonroad.lanes import commonroad_lane_graph

    network = getattr(scenario, "lanelet_network", None)
    if network is None or not network.lanelets:
        return None
    return commonroad_lane_graph(network)
