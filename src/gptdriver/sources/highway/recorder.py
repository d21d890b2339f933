"""Snapshots of every vehicle of a highway-env road, one per 0.5 s sample.

A :class:`VehicleLog` is what the frame converter reads; it holds no highway-env objects, so it
pickles between processes and can be built from a live episode as it runs::

    recorder = VehicleRecorder(scene_id="highway-s0-0000", ego=env.vehicle)
    recorder.record(env.road, time=0.0)
    ...  # after each 0.5 s env step
    recorder.record(env.road, time=env.time)
    log = recorder.log

Positions and headings are stored in a **y-up world** (highway-env's y-down coordinates flipped
with :func:`gptdriver.frames.geometry.y_down_to_y_up`), headings counter-clockwise from +x and
steering angles positive to the left, so every later step works in one right-handed frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from gptdriver.frames.geometry import y_down_to_y_up
from gptdriver.frames.lane_graph import LaneGraph

if TYPE_CHECKING:
    from highway_env.vehicle.kinematics import Vehicle

TRUCK_MIN_LENGTH_M = 7.0


@dataclass(frozen=True)
class VehicleSample:
    """All vehicles on the road at one sample. N vehicles, arrays aligned with ``ids``.

    time: seconds since the scene started.
    ids: (N,) stable vehicle ids (the ego's is the log's ``ego_id``).
    positions: (N, 2) centres, y-up world, metres.
    headings: (N,) radians CCW from world +x.
    speeds: (N,) m/s along the heading.
    velocities: (N, 2) m/s, y-up world.
    steering: (N,) front-wheel angle of the last action, radians, positive to the left.
    crashed: (N,) bool, the vehicle has been in a collision.
    lanes: N lane indexes as ``from>to>id`` strings.
    """

    time: float
    ids: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    velocities: np.ndarray
    steering: np.ndarray
    crashed: np.ndarray
    lanes: tuple[str, ...]

    def index_of(self, vehicle_id: int) -> int | None:
        found = np.flatnonzero(self.ids == vehicle_id)
        return int(found[0]) if found.size else None


@dataclass(frozen=True)
class VehicleInfo:
    """What does not change about a vehicle: its box and category."""

    length: float
    width: float
    category: str


@dataclass
class VehicleLog:
    """The samples of one scene, 0.5 s apart, the static facts of each vehicle seen, and the road's
    lanes (y-up world; None for a log made without a road)."""

    scene_id: str
    ego_id: int
    samples: list[VehicleSample] = field(default_factory=list)
    vehicles: dict[int, VehicleInfo] = field(default_factory=dict)
    lane_graph: LaneGraph | None = None

    def __len__(self) -> int:
        return len(self.samples)


def category_of(vehicle: Vehicle) -> str:
    """``truck`` for a vehicle whose type says so (or that is truck-sized), else ``car``."""
    if "truck" in type(vehicle).__name__.lower() or vehicle.LENGTH >= TRUCK_MIN_LENGTH_M:
        return "truck"
    return "car"


class VehicleRecorder:
    """Builds a :class:`VehicleLog` from a road, one :meth:`record` call per sample.

    Vehicle ids are given in order of first appearance (the ego is 0), so the same simulation
    gives the same ids.
    """

    def __init__(self, scene_id: str, ego: Vehicle):
        self._ego = ego
        self._ids: dict[int, int] = {id(ego): 0}
        self._keep_alive: list[Vehicle] = [ego]  # id() is only unique while the object lives
        self.log = VehicleLog(scene_id=scene_id, ego_id=0)

    def _id_of(self, vehicle: Vehicle) -> int:
        key = id(vehicle)
        if key not in self._ids:
            self._ids[key] = len(self._ids)
            self._keep_alive.append(vehicle)
        return self._ids[key]

    def record(self, road, time: float) -> VehicleSample:
        """Snapshot every vehicle on ``road`` (the ego first) and append the sample to the log.

        The first call also reads the road's lanes (the network does not change in an episode)."""
        if self.log.lane_graph is None:
            from gptdriver.sources.highway.lanes import highway_lane_graph

            self.log.lane_graph = highway_lane_graph(road.network)
        vehicles = [self._ego] + [v for v in road.vehicles if v is not self._ego]
        ids = np.array([self._id_of(v) for v in vehicles], dtype=np.int64)
        for vehicle, vehicle_id in zip(vehicles, ids):
            if int(vehicle_id) not in self.log.vehicles:
                self.log.vehicles[int(vehicle_id)] = VehicleInfo(
                    float(vehicle.LENGTH), float(vehicle.WIDTH), category_of(vehicle)
                )
        positions, headings = y_down_to_y_up(
            np.array([v.position for v in vehicles], dtype=np.float64), np.array([v.heading for v in vehicles])
        )
        speeds = np.array([v.speed for v in vehicles], dtype=np.float64)
        velocities = speeds[:, None] * np.column_stack([np.cos(headings), np.sin(headings)])
        steering = -np.array([float(v.action.get("steering", 0.0)) for v in vehicles])
        sample = VehicleSample(
            time=float(time),
            ids=ids,
            positions=positions,
            headings=headings,
            speeds=speeds,
            velocities=velocities,
            steering=steering,
            crashed=np.array([bool(v.crashed) for v in vehicles]),
            lanes=tuple(">".join(str(part) for part in v.lane_index) for v in vehicles),
        )
        self.log.samples.append(sample)
        return sample
