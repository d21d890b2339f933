"""Frames from recorded traffic: one recorded vehicle is the ego, the others are its objects.

A vehicle can be the ego at a time step when it is recorded for the 2 s before it and the 3 s after
it; those samples, taken at 2 Hz, are its history and its human future. Frames lie on the 0.5 s
grid of the recording (absolute time steps that are multiples of 0.5 s), so every ego of a file is
sampled at the same moments.

Ego-frame geometry goes through :mod:`gptdriver.frames.geometry` (CommonRoad is y up already).
Kinematics use only the past: velocity from the displacement over the last 0.5 s (as VAD's
converter does for nuScenes), acceleration from the change of recorded speed over 0.5 s and the
centripetal term speed x yaw rate, yaw rate from the change of the unwrapped heading over 0.5 s.
The recorded speed stands in for the CAN bus speed; recordings have no steering. The map comes
from the file's lanelet network: the ego's lanelet is found by geometry
(:func:`~gptdriver.frames.lane_graph.current_lane`) and the route continues through successors by
the command, as for every source.
"""

from __future__ import annotations

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.geometry import command_from_future, world_heading_to_ego, world_to_ego, world_vectors_to_ego
from gptdriver.frames.lane_graph import current_lane, road_map_at
from gptdriver.frames.object_prediction import PredictionModel
from gptdriver.frames.types import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    STEP_SECONDS,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)
from gptdriver.sources.commonroad.reader import RecordedScenario

SOURCE = "commonroad"
EGO_CATEGORIES = frozenset({"car", "truck", "bus", "motorcycle"})
# CommonRoad shapes are 2-D; boxes get a nominal height and lie on the ground (z = 0).
BOX_HEIGHT_M = 1.5


def steps_per_sample(scenario: RecordedScenario) -> int:
    """Time steps per 0.5 s sample; the scenario's step must divide 0.5 s."""
    steps = round(STEP_SECONDS / scenario.dt)
    if steps < 1 or abs(steps * scenario.dt - STEP_SECONDS) > 1e-6:
        raise GptDriverError(
            f"{scenario.path}: time step {scenario.dt} s does not divide the {STEP_SECONDS} s frame step"
        )
    return steps


def frame_columns(scenario: RecordedScenario, row: int) -> np.ndarray:
    """Columns at which vehicle ``row`` can be the ego: on the 0.5 s grid, recorded 2 s before and 3 s after."""
    if scenario.categories[row] not in EGO_CATEGORIES:
        return np.zeros(0, dtype=np.int64)
    sub = steps_per_sample(scenario)
    present = scenario.present[row]
    n = len(present)
    offsets = sub * np.arange(-HISTORY_STEPS, FUTURE_STEPS + 1)  # (11,) history, now, future
    columns = np.arange(HISTORY_STEPS * sub, n - FUTURE_STEPS * sub)
    columns = columns[(scenario.first_step + columns) % sub == 0]
    if columns.size == 0:
        return columns
    return columns[present[columns[:, None] + offsets[None, :]].all(axis=1)]


def frame_token(scenario: RecordedScenario, row: int, column: int) -> str:
    return f"{scenario.scenario_id}/{scenario.vehicle_ids[row]}/{scenario.first_step + column}"


def scene_id(scenario: RecordedScenario, row: int) -> str:
    """Map id + ego id: the ego's stretch of driving in that map's traffic."""
    return f"{scenario.map_id}/{scenario.vehicle_ids[row]}"


def build_frame(
    scenario: RecordedScenario,
    row: int,
    column: int,
    *,
    radius_m: float,
    prediction: PredictionModel,
    rng: np.random.Generator,
) -> Frame:
    """The Frame of ego ``row`` at ``column`` (one of :func:`frame_columns`), objects within ``radius_m``."""
    sub = steps_per_sample(scenario)
    history_columns = column + sub * np.arange(-HISTORY_STEPS, 1)  # (5,) t-2 s .. t
    future_columns = column + sub * np.arange(1, FUTURE_STEPS + 1)  # (6,) t+0.5 s .. t+3 s
    position = scenario.positions[row, column]
    heading = float(scenario.headings[row, column])
    speed = float(scenario.speeds[row, column])

    history = world_to_ego(scenario.positions[row, history_columns], position, heading)  # (5, 2)
    future = world_to_ego(scenario.positions[row, future_columns], position, heading)  # (6, 2)
    yaw_rate = (heading - float(scenario.headings[row, column - sub])) / STEP_SECONDS
    longitudinal = (speed - float(scenario.speeds[row, column - sub])) / STEP_SECONDS
    ego = EgoState(
        history=history,
        velocity=(history[-1] - history[-2]) / STEP_SECONDS,
        # x right, y forward: a left turn (yaw rate > 0) pulls the ego towards -x.
        acceleration=np.array([-speed * yaw_rate, longitudinal]),
        yaw_rate=yaw_rate,
        length=float(scenario.lengths[row]),
        width=float(scenario.widths[row]),
        can_speed=speed,
        steering_curvature=None,
    )

    here = scenario.present[:, column].copy()
    here[row] = False
    distance = np.hypot(*(scenario.positions[:, column] - position).T)
    others = np.flatnonzero(here & (distance <= radius_m))
    centres = world_to_ego(scenario.positions[others, column], position, heading)  # (N, 2)
    yaws = world_heading_to_ego(scenario.headings[others, column], heading)  # (N,)
    object_headings = scenario.headings[others, column]
    world_velocities = scenario.speeds[others, column, None] * np.column_stack(
        [np.cos(object_headings), np.sin(object_headings)]
    )
    velocities = world_vectors_to_ego(world_velocities, heading)  # (N, 2)
    boxes = np.column_stack(
        [
            centres,
            np.zeros(len(others)),
            scenario.lengths[others],
            scenario.widths[others],
            np.full(len(others), BOX_HEIGHT_M),
            yaws,
        ]
    )
    future_cells = np.ix_(others, future_columns)
    future_mask = scenario.present[future_cells]  # (N, 6)
    object_future = np.where(
        future_mask[..., None], world_to_ego(np.nan_to_num(scenario.positions[future_cells]), position, heading), 0.0
    )
    object_future_yaw = np.where(
        future_mask, world_heading_to_ego(np.nan_to_num(scenario.headings[future_cells]), heading), yaws[:, None]
    )
    predicted, predicted_mask = prediction.predict(centres, velocities, object_future, future_mask, rng)
    command = command_from_future(future)
    graph = scenario.lane_graph
    road_map = None
    if graph is not None:
        road_map = road_map_at(graph, position, heading, current_lane(graph, position, heading), command)

    observation = Observation(
        token=frame_token(scenario, row, column),
        scene_id=scene_id(scenario, row),
        source=SOURCE,
        timestamp=(scenario.first_step + column) * scenario.dt,
        ego=ego,
        objects=PerceivedObjects(
            categories=tuple(scenario.categories[i] for i in others),
            boxes=boxes.reshape(-1, 7),
            velocities=velocities.reshape(-1, 2),
            predicted_future=predicted.reshape(-1, FUTURE_STEPS, 2),
            predicted_mask=predicted_mask.reshape(-1, FUTURE_STEPS),
        ),
        command=command,
        road_map=road_map,
    )
    truth = GroundTruth(
        future=future,
        future_mask=np.ones(FUTURE_STEPS, dtype=bool),
        object_future=object_future.reshape(-1, FUTURE_STEPS, 2),
        object_future_mask=future_mask.reshape(-1, FUTURE_STEPS),
        object_future_yaw=object_future_yaw.reshape(-1, FUTURE_STEPS),
    )
    return Frame.build(observation, truth)
