"""Frames <-> an Arrow table, one row per frame.

Nested arrays are stored flattened in list columns (row-major), with their shapes fixed by the
Frame: e.g. ``object_boxes`` holds N x 7 numbers for a frame with N objects. Loading slices one
flat numpy buffer per column, so a 10,000-frame dataset loads in a few seconds.

Schema 2 adds the map (``map_*`` columns, null in a frame without one): per lane its id, width,
number of centreline points and successor ids, all lanes' points flattened in one column, the
route's lane ids and the map's bad-geometry counts. Schema 1 datasets load with no map.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from gptdriver.errors import DatasetError, GptDriverError
from gptdriver.frames.roadmap import Lane, RoadMap
from gptdriver.frames.types import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    Command,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)

SCHEMA_VERSION = 2
READABLE_SCHEMA_VERSIONS = (1, 2)  # a schema 1 dataset has no map columns

# Per-object list columns and the shape of one object's values.
_OBJECT_COLUMNS: dict[str, tuple[int, ...]] = {
    "object_boxes": (7,),
    "object_velocities": (2,),
    "object_predicted_future": (FUTURE_STEPS, 2),
    "object_predicted_mask": (FUTURE_STEPS,),
    "object_future": (FUTURE_STEPS, 2),
    "object_future_mask": (FUTURE_STEPS,),
    "object_future_yaw": (FUTURE_STEPS,),
}
_BOOL_OBJECT_COLUMNS = {"object_predicted_mask", "object_future_mask"}

SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("scene_id", pa.string()),
        ("source", pa.string()),
        ("timestamp", pa.float64()),
        ("command", pa.string()),
        ("ego_history", pa.list_(pa.float64())),
        ("ego_velocity", pa.list_(pa.float64())),
        ("ego_acceleration", pa.list_(pa.float64())),
        ("ego_yaw_rate", pa.float64()),
        ("ego_length", pa.float64()),
        ("ego_width", pa.float64()),
        ("ego_can_speed", pa.float64()),
        ("ego_steering_curvature", pa.float64()),
        ("future", pa.list_(pa.float64())),
        ("future_mask", pa.list_(pa.bool_())),
        ("ego_crashed", pa.bool_()),
        ("object_categories", pa.list_(pa.string())),
    ]
    + [(name, pa.list_(pa.bool_() if name in _BOOL_OBJECT_COLUMNS else pa.float64())) for name in _OBJECT_COLUMNS]
    + [
        ("map_lane_ids", pa.list_(pa.string())),
        ("map_lane_widths", pa.list_(pa.float64())),
        ("map_lane_sizes", pa.list_(pa.int32())),  # centreline points per lane
        ("map_lane_points", pa.list_(pa.float64())),  # every lane's (P, 2) points, flattened in order
        ("map_lane_successors", pa.list_(pa.list_(pa.string()))),
        ("map_route", pa.list_(pa.string())),
        ("map_skipped_lanes", pa.int32()),
        ("map_route_dead_end", pa.bool_()),
    ]
)
MAP_COLUMNS = [name for name in SCHEMA.names if name.startswith("map_")]


def _map_row(road_map: RoadMap | None) -> dict:
    if road_map is None:
        return {name: None for name in MAP_COLUMNS}
    lanes = road_map.lanes
    return {
        "map_lane_ids": [lane.lane_id for lane in lanes],
        "map_lane_widths": [lane.width for lane in lanes],
        "map_lane_sizes": [len(lane.centreline) for lane in lanes],
        "map_lane_points": np.concatenate([lane.centreline.ravel() for lane in lanes]) if lanes else [],
        "map_lane_successors": [list(lane.successors) for lane in lanes],
        "map_route": list(road_map.route),
        "map_skipped_lanes": road_map.skipped_lanes,
        "map_route_dead_end": road_map.route_dead_end,
    }


def frames_to_table(frames: Sequence[Frame]) -> pa.Table:
    columns: dict[str, list] = {name: [] for name in SCHEMA.names}
    for frame in frames:
        obs, ego, objects, truth = frame.observation, frame.ego, frame.objects, frame.truth
        row = {
            "token": obs.token,
            "scene_id": obs.scene_id,
            "source": obs.source,
            "timestamp": obs.timestamp,
            "command": obs.command.value,
            "ego_history": ego.history.ravel(),
            "ego_velocity": ego.velocity,
            "ego_acceleration": ego.acceleration,
            "ego_yaw_rate": ego.yaw_rate,
            "ego_length": ego.length,
            "ego_width": ego.width,
            "ego_can_speed": ego.can_speed,
            "ego_steering_curvature": ego.steering_curvature,
            "future": truth.future.ravel(),
            "future_mask": truth.future_mask,
            "ego_crashed": truth.ego_crashed,
            "object_categories": list(objects.categories),
            "object_boxes": objects.boxes.ravel(),
            "object_velocities": objects.velocities.ravel(),
            "object_predicted_future": objects.predicted_future.ravel(),
            "object_predicted_mask": objects.predicted_mask.ravel(),
            "object_future": truth.object_future.ravel(),
            "object_future_mask": truth.object_future_mask.ravel(),
            "object_future_yaw": truth.object_future_yaw.ravel(),
            **_map_row(obs.road_map),
        }
        for name, value in row.items():
            columns[name].append(value)
    arrays = [pa.array(columns[f.name], type=f.type) for f in SCHEMA]
    return pa.Table.from_arrays(arrays, schema=SCHEMA)


def _flat(table: pa.Table, name: str, dtype, *, nullable: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A list column as (flat values, offsets); a null row (where ``nullable``) holds no values."""
    chunked = table.column(name)
    if not chunked.num_chunks:  # an empty table's; combine_chunks would build an array with pa.array
        return np.empty(0, dtype), np.zeros(1, np.int32)
    column = chunked.combine_chunks()
    if column.null_count and not nullable:
        raise DatasetError(f"column {name!r} has missing rows")
    return _numpy(column.values).astype(dtype, copy=False), _numpy(column.offsets)


# The numpy dtype of each primitive type in SCHEMA's list columns and their offsets.
_NUMPY_DTYPES = {pa.float64(): np.float64, pa.int32(): np.int32, pa.bool_(): np.bool_}


def _numpy(array: pa.Array) -> np.ndarray:
    """A primitive Arrow array without nulls as numpy, read from its data buffer.

    Not ``Array.to_numpy``: that imports pandas on its first call, which stays resident (about
    50 MiB) in every process that reads a dataset, the planner's among them.
    """
    if array.null_count:
        raise DatasetError(f"a list column holds {array.null_count} missing values")
    data = array.buffers()[1]
    if data is None:  # an empty array may have no buffer
        return np.empty(0, _NUMPY_DTYPES[array.type])
    if array.type == pa.bool_():  # one bit a value, least significant first
        bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
        return bits[array.offset : array.offset + len(array)].astype(bool)
    dtype = _NUMPY_DTYPES[array.type]
    return np.frombuffer(data, dtype, count=array.offset + len(array))[array.offset :]


def _conform(table: pa.Table, where: str) -> pa.Table:
    """The table cast to :data:`SCHEMA`; a column that cannot be is named in the error."""
    if table.schema.equals(SCHEMA):
        return table
    for target in SCHEMA:
        column = table.column(target.name)
        if column.type.equals(target.type):
            continue
        try:
            column.cast(target.type)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError):
            raise DatasetError(f"{where}: column {target.name!r} holds {column.type}, expected {target.type}") from None
    return table.cast(SCHEMA)


def table_to_frames(table: pa.Table, where: str = "dataset") -> list[Frame]:
    """Rebuild validated Frames from a table written by :func:`frames_to_table`.

    ``where`` names the file in error messages.
    """
    missing = [name for name in SCHEMA.names if name not in table.column_names and name not in MAP_COLUMNS]
    if missing:
        raise DatasetError(f"{where}: missing columns {missing}; not a gptdriver dataset of schema {SCHEMA_VERSION}")
    for name in MAP_COLUMNS:  # schema 1: no map in any frame
        if name not in table.column_names:
            table = table.append_column(SCHEMA.field(name), pa.nulls(table.num_rows, SCHEMA.field(name).type))
    table = _conform(table.select(SCHEMA.names), where)
    n = table.num_rows
    scalars = {
        name: table.column(name).to_pylist()
        for name in (
            "token",
            "scene_id",
            "source",
            "timestamp",
            "command",
            "ego_yaw_rate",
            "ego_length",
            "ego_width",
            "ego_can_speed",
            "ego_steering_curvature",
            "ego_crashed",
            "object_categories",
        )
    }
    fixed = {
        "ego_history": (HISTORY_STEPS + 1, 2),
        "ego_velocity": (2,),
        "ego_acceleration": (2,),
        "future": (FUTURE_STEPS, 2),
        "future_mask": (FUTURE_STEPS,),
    }
    fixed_arrays = {}
    for name, shape in fixed.items():
        values, _ = _flat(table, name, bool if name == "future_mask" else np.float64)
        if values.size != n * int(np.prod(shape)):
            raise DatasetError(f"{where}: column {name!r} has the wrong number of values")
        fixed_arrays[name] = values.reshape((n, *shape))
    object_arrays = {
        name: _flat(table, name, bool if name in _BOOL_OBJECT_COLUMNS else np.float64) for name in _OBJECT_COLUMNS
    }
    road_maps = _road_maps(table, where, scalars["token"])

    frames = []
    for i in range(n):
        token = scalars["token"][i]
        categories = tuple(scalars["object_categories"][i] or ())
        k = len(categories)
        per_object = {}
        for name, shape in _OBJECT_COLUMNS.items():
            values, offsets = object_arrays[name]
            chunk = values[offsets[i] : offsets[i + 1]]
            if chunk.size != k * int(np.prod(shape)):
                raise DatasetError(f"{where}: frame {token!r}, column {name!r}: {chunk.size} values for {k} objects")
            per_object[name] = chunk.reshape((k, *shape))
        try:
            command = Command(scalars["command"][i])
        except ValueError:
            raise DatasetError(
                f"{where}: frame {token!r}, field 'command': unknown {scalars['command'][i]!r}"
            ) from None
        observation = Observation(
            token=token,
            scene_id=scalars["scene_id"][i],
            source=scalars["source"][i],
            timestamp=scalars["timestamp"][i],
            ego=EgoState(
                history=fixed_arrays["ego_history"][i],
                velocity=fixed_arrays["ego_velocity"][i],
                acceleration=fixed_arrays["ego_acceleration"][i],
                yaw_rate=scalars["ego_yaw_rate"][i],
                length=scalars["ego_length"][i],
                width=scalars["ego_width"][i],
                can_speed=scalars["ego_can_speed"][i],
                steering_curvature=scalars["ego_steering_curvature"][i],
            ),
            objects=PerceivedObjects(
                categories=categories,
                boxes=per_object["object_boxes"],
                velocities=per_object["object_velocities"],
                predicted_future=per_object["object_predicted_future"],
                predicted_mask=per_object["object_predicted_mask"],
            ),
            command=command,
            road_map=road_maps[i],
        )
        truth = GroundTruth(
            future=fixed_arrays["future"][i],
            future_mask=fixed_arrays["future_mask"][i],
            object_future=per_object["object_future"],
            object_future_mask=per_object["object_future_mask"],
            object_future_yaw=per_object["object_future_yaw"],
            ego_crashed=scalars["ego_crashed"][i],
        )
        try:
            frames.append(Frame.build(observation, truth))
        except GptDriverError as exc:
            raise DatasetError(f"{where}: {exc}") from None
    return frames


def _road_maps(table: pa.Table, where: str, tokens: list[str]) -> list[RoadMap | None]:
    """The map of every row (None where its ``map_lane_ids`` is null), not yet validated."""
    columns = {name: table.column(name).to_pylist() for name in MAP_COLUMNS if name != "map_lane_points"}
    values, offsets = _flat(table, "map_lane_points", np.float64, nullable=True)  # null: a frame with no map
    maps: list[RoadMap | None] = []
    for i, token in enumerate(tokens):
        ids = columns["map_lane_ids"][i]
        if ids is None:
            maps.append(None)
            continue
        widths, sizes, successors = (
            columns[name][i] or [] for name in ("map_lane_widths", "map_lane_sizes", "map_lane_successors")
        )
        flat = values[offsets[i] : offsets[i + 1]]
        if not len(ids) == len(widths) == len(sizes) == len(successors) or flat.size != 2 * sum(sizes):
            raise DatasetError(f"{where}: frame {token!r}, map columns disagree on the number of lanes or points")
        ends = np.cumsum([0, *sizes])
        lanes = tuple(
            Lane(lane_id, flat[2 * a : 2 * b].reshape(-1, 2), width, tuple(following or ()))
            for lane_id, width, a, b, following in zip(ids, widths, ends[:-1], ends[1:], successors)
        )
        maps.append(
            RoadMap(
                lanes=lanes,
                route=tuple(columns["map_route"][i] or ()),
                skipped_lanes=columns["map_skipped_lanes"][i] or 0,
                route_dead_end=bool(columns["map_route_dead_end"][i]),
            )
        )
    return maps
