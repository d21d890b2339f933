"""A :class:`~gptdriver.sources.highway.recorder.VehicleLog` sample -> an Observation or a Frame.

* :func:`observation_at` uses only the samples up to ``step`` (2 s of history), so it serves a
  live, closed-loop episode as well as a finished log. Its objects' predicted futures come from a
  prediction model that needs no ground truth (any but ``noisy-gt``).
* :func:`frame_at` adds the ground truth, and so needs 3 s of logged future after ``step``: the
  ego's human future, the objects' true futures (masked where a vehicle left the road) and whether
  the ego had crashed. Its command is the nuScenes one, from the human future.

Both transform the y-up world of the log into the ego frame at ``step`` (x right, y forward) with
:mod:`gptdriver.frames.geometry`. Ego motion (yaw rate, acceleration) is differenced over the last
0.5 s of the log; acceleration is (-speed * yaw rate, d speed / dt), the centripetal and
longitudinal parts in the ego frame. Steering curvature follows highway-env's kinematic bicycle
model: 2 sin(beta) / length with beta = atan(tan(steering) / 2), positive to the left.
"""

from __future__ import annotations

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.geometry import (
    command_from_future,
    world_heading_to_ego,
    world_to_ego,
    world_vectors_to_ego,
    wrap_angle,
)
from gptdriver.frames.lane_graph import road_map_at
from gptdriver.frames.object_prediction import NoisyGroundTruthPrediction, ObjectMotion, PredictionModel
from gptdriver.frames.types import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    STEP_SECONDS,
    Command,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)
from gptdriver.sources.highway.recorder import VehicleLog, VehicleSample

OBJECT_HEIGHT_M = 1.5
DEFAULT_OBJECT_RANGE_M = 50.0


def frame_token(scene_id: str, step: int) -> str:
    return f"{scene_id}-t{step:03d}"


def frame_steps(log: VehicleLog) -> range:
    """The steps of a log that have 2 s of history and 3 s of future, i.e. can become Frames."""
    return range(HISTORY_STEPS, len(log) - FUTURE_STEPS)


def _check_history(log: VehicleLog, step: int) -> None:
    if not HISTORY_STEPS <= step < len(log):
        raise GptDriverError(
            f"scene {log.scene_id}: step {step} needs {HISTORY_STEPS} earlier samples (2 s) in a log of {len(log)}"
        )


def _ego_state(log: VehicleLog, step: int) -> EgoState:
    samples = log.samples[step - HISTORY_STEPS : step + 1]
    ego = [sample.index_of(log.ego_id) for sample in samples]
    positions = np.array([s.positions[i] for s, i in zip(samples, ego)])  # (5, 2) y-up world
    now, before = samples[-1], samples[-2]
    i_now, i_before = ego[-1], ego[-2]
    heading, speed = float(now.headings[i_now]), float(now.speeds[i_now])
    yaw_rate = float(wrap_angle(heading - before.headings[i_before])) / STEP_SECONDS
    longitudinal_acceleration = (speed - float(before.speeds[i_before])) / STEP_SECONDS
    info = log.vehicles[log.ego_id]
    beta = np.arctan(0.5 * np.tan(now.steering[i_now]))
    return EgoState(
        history=world_to_ego(positions, positions[-1], heading),
        velocity=world_vectors_to_ego(now.velocities[i_now], heading),
        acceleration=np.array([-speed * yaw_rate, longitudinal_acceleration]),
        yaw_rate=yaw_rate,
        length=info.length,
        width=info.width,
        can_speed=speed,
        steering_curvature=float(2.0 * np.sin(beta) / info.length),
    )


def _objects_in_range(log: VehicleLog, step: int, object_range_m: float) -> np.ndarray:
    """Indexes (into the sample at ``step``) of the other vehicles within range, nearest first."""
    now = log.samples[step]
    ego = now.index_of(log.ego_id)
    distance = np.hypot(*(now.positions - now.positions[ego]).T)
    others = np.flatnonzero((distance <= object_range_m) & (now.ids != log.ego_id))
    return others[np.lexsort((now.ids[others], distance[others]))]


def _track(samples: list[VehicleSample], vehicle_ids: np.ndarray):
    """Positions (M, T, 2), headings (M, T) and presence (M, T) of vehicles over samples."""
    m, t = len(vehicle_ids), len(samples)
    positions, headings = np.zeros((m, t, 2)), np.zeros((m, t))
    present = np.zeros((m, t), dtype=bool)
    for k, sample in enumerate(samples):
        match = vehicle_ids[:, None] == sample.ids[None, :]
        found = match.any(axis=1)
        index = match.argmax(axis=1)
        present[:, k] = found
        positions[found, k] = sample.positions[index[found]]
        headings[found, k] = sample.headings[index[found]]
    return positions, headings, present


def _perceived(log: VehicleLog, step: int, object_range_m: float):
    """The objects at ``step``: their indexes in that sample, ids, categories, boxes (N, 7),
    velocities (N, 2), ego frame, and their motion: each one's change of speed and of heading over
    the last 0.5 s (none for one that was not on the road then)."""
    now = log.samples[step]
    ego = now.index_of(log.ego_id)
    origin, heading = now.positions[ego], float(now.headings[ego])
    index = _objects_in_range(log, step, object_range_m)
    ids = now.ids[index]
    infos = [log.vehicles[int(i)] for i in ids]
    centres = world_to_ego(now.positions[index], origin, heading).reshape(-1, 2)
    boxes = np.column_stack(
        [
            centres,
            np.full(len(ids), OBJECT_HEIGHT_M / 2),  # box centre above the road
            [info.length for info in infos],
            [info.width for info in infos],
            np.full(len(ids), OBJECT_HEIGHT_M),
            world_heading_to_ego(now.headings[index], heading),
        ]
    ).reshape(-1, 7)
    velocities = world_vectors_to_ego(now.velocities[index], heading).reshape(-1, 2)
    before = log.samples[step - 1]
    match = ids[:, None] == before.ids[None, :]
    seen = match.any(axis=1)
    earlier = match.argmax(axis=1)  # the ego is always in the sample before
    speed_before = np.where(seen, before.speeds[earlier], now.speeds[index])
    heading_before = np.where(seen, before.headings[earlier], now.headings[index])
    motion = ObjectMotion(
        accelerations=(now.speeds[index] - speed_before) / STEP_SECONDS,
        yaw_rates=wrap_angle(now.headings[index] - heading_before) / STEP_SECONDS,
    )
    return index, ids, tuple(info.category for info in infos), boxes, velocities, motion


def _road_map(log: VehicleLog, step: int, command: Command):
    """The ego-frame map at ``step`` from the log's lane graph, routed by ``command``; None
    without a graph."""
    if log.lane_graph is None:
        return None
    now = log.samples[step]
    ego = now.index_of(log.ego_id)
    return road_map_at(log.lane_graph, now.positions[ego], float(now.headings[ego]), now.lanes[ego], command)


def _observation(
    log, step, ego, categories, boxes, velocities, predicted, predicted_mask, command, source
) -> Observation:
    return Observation(
        token=frame_token(log.scene_id, step),
        scene_id=log.scene_id,
        source=source,
        timestamp=log.samples[step].time,
        ego=ego,
        objects=PerceivedObjects(
            categories=categories,
            boxes=boxes,
            velocities=velocities,
            predicted_future=predicted,
            predicted_mask=predicted_mask,
        ),
        command=command,
        road_map=_road_map(log, step, command),
    )


def observation_at(
    log: VehicleLog,
    step: int,
    *,
    command: Command,
    prediction: PredictionModel,
    rng: np.random.Generator,
    source: str = "highway-env",
    object_range_m: float = DEFAULT_OBJECT_RANGE_M,
) -> Observation:
    """What a planner sees at ``step`` of a (possibly still running) log: history only, no future.

    ``command`` is the mission command (e.g. :func:`gptdriver.sources.highway.ego.route_command`
    of the live ego). ``prediction`` must not need ground truth: ``noisy-gt`` is refused.
    """
    if isinstance(prediction, NoisyGroundTruthPrediction):
        raise GptDriverError(
            "the noisy-gt prediction needs the logged future; live observations take a prediction that "
            "needs none (constant-velocity, constant-deceleration, constant-turn-rate)"
        )
    _check_history(log, step)
    _, ids, categories, boxes, velocities, motion = _perceived(log, step, object_range_m)
    unknown = np.zeros((len(ids), FUTURE_STEPS, 2))
    predicted, mask = prediction.predict(
        boxes[:, :2], velocities, unknown, np.zeros(unknown.shape[:2], bool), rng, motion
    )
    return _observation(
        log, step, _ego_state(log, step), categories, boxes, velocities, predicted, mask, command, source
    ).validated()


def frame_at(
    log: VehicleLog,
    step: int,
    *,
    prediction: PredictionModel,
    rng: np.random.Generator,
    source: str = "highway-env",
    object_range_m: float = DEFAULT_OBJECT_RANGE_M,
) -> Frame:
    """The Frame at ``step``: the observation plus the logged 3 s future (which must exist)."""
    _check_history(log, step)
    if step + FUTURE_STEPS >= len(log):
        raise GptDriverError(
            f"scene {log.scene_id}: step {step} needs {FUTURE_STEPS} later samples (3 s) in a log of {len(log)}"
        )
    now = log.samples[step]
    i_ego = now.index_of(log.ego_id)
    origin, heading = now.positions[i_ego], float(now.headings[i_ego])
    future_samples = log.samples[step + 1 : step + 1 + FUTURE_STEPS]

    ego = _ego_state(log, step)
    ego_track, _, _ = _track(future_samples, np.array([log.ego_id]))
    future = world_to_ego(ego_track[0], origin, heading)

    index, ids, categories, boxes, velocities, motion = _perceived(log, step, object_range_m)
    tracks, track_headings, present = _track(future_samples, ids)
    # Where a vehicle has left the road, hold its last known pose (masked out anyway).
    last_position, last_heading = now.positions[index], now.headings[index]
    for k in range(FUTURE_STEPS):
        tracks[~present[:, k], k] = last_position[~present[:, k]]
        track_headings[~present[:, k], k] = last_heading[~present[:, k]]
        last_position = tracks[:, k]
        last_heading = track_headings[:, k]
    object_future = world_to_ego(tracks, origin, heading).reshape(-1, FUTURE_STEPS, 2)
    object_future_yaw = world_heading_to_ego(track_headings, heading).reshape(-1, FUTURE_STEPS)
    predicted, predicted_mask = prediction.predict(boxes[:, :2], velocities, object_future, present, rng, motion)

    observation = _observation(
        log,
        step,
        ego,
        categories,
        boxes,
        velocities,
        predicted,
        predicted_mask,
        command_from_future(future),
        source,
    )
    truth = GroundTruth(
        future=future,
        future_mask=np.ones(FUTURE_STEPS, dtype=bool),
        object_future=object_future,
        object_future_mask=present,
        object_future_yaw=object_future_yaw,
        ego_crashed=bool(now.crashed[i_ego]),
    )
    return Frame.build(observation, truth)
