"""One nuScenes key frame (sample) as a Frame, following VAD's converter.

Everything is expressed in the sample's LIDAR_TOP frame: global -> ego (ego pose) -> LiDAR
(calibrated sensor). In nuScenes that frame has x to the right, y forward and z up, which is our
ego frame, and the ego's reference point is the LiDAR itself (VAD tracks the LiDAR's global pose).

* Objects: the sample's annotations; box yaw in the LiDAR frame (CCW from +x); velocity from the
  devkit's ``box_velocity`` (0 where it cannot be estimated). Their futures follow the
  annotations' ``next`` links over up to 6 key frames (mask 1 while the track goes on).
* Ego future: the LiDAR positions of the next 6 samples; missing ones (scene end) repeat the last
  known one and are masked, so a frame is complete only with all 6. Command: final lateral offset.
* Ego history: ``prev`` links over 4 samples; before a scene starts it is extrapolated at the
  earliest known step, as VAD does (at the first sample, from the step to the next sample).
* Ego state: velocity from the LiDAR displacement over the last sample interval, yaw rate from
  the ego pose's yaw; acceleration, CAN speed and curvature from the CAN bus where it is present
  (acceleration (0, 0) and None otherwise); size 4.084 x 1.85 m.
* Map (with ``import nuscenes --maps``): cut from the scene's lane graph (:mod:`.lanes`) at the
  LiDAR's global position and forward heading; the current lane found by geometry
  (:func:`~gptdriver.frames.lane_graph.current_lane`) and the route continued through the outgoing
  lanes that agree with the command. None without ``--maps``.

The devkit is passed in (a ``nuscenes.nuscenes.NuScenes``); this module imports no devkit code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gptdriver.frames.categories import is_known
from gptdriver.frames.geometry import command_from_future, wrap_angle
from gptdriver.frames.lane_graph import LaneGraph, current_lane, road_map_at
from gptdriver.frames.object_prediction import PredictionModel
from gptdriver.frames.types import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)
from gptdriver.sources.nuscenes.can_bus import CanState

SOURCE = "nuscenes"
LIDAR = "LIDAR_TOP"
EGO_LENGTH_M, EGO_WIDTH_M = 4.084, 1.85
WHEELBASE_M = 2.588  # kappa = 2 * steering / wheelbase (VAD)


def quaternion_matrix(wxyz) -> np.ndarray:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z), as nuScenes stores rotations."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _yaw(rotation: np.ndarray) -> float:
    """Heading of a rotation's x axis in the x-y plane, CCW from +x."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


@dataclass(frozen=True)
class SensorPose:
    """The global pose of one sample's LIDAR_TOP, and of the ego at that moment.

    origin: (3,) LiDAR position, global metres. rotation: (3, 3) LiDAR axes in global coordinates.
    ego_yaw: ego pose heading, global, CCW from +x. time: seconds.
    """

    origin: np.ndarray
    rotation: np.ndarray
    ego_yaw: float
    time: float

    @property
    def heading(self) -> float:
        """Global heading (CCW from +x) of the LiDAR's y axis: the ego frame's forward."""
        return float(np.arctan2(self.rotation[1, 1], self.rotation[0, 1]))

    def to_local(self, points) -> np.ndarray:
        """Global points (..., 3) in this LiDAR frame."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.rotation

    def vectors_to_local(self, vectors) -> np.ndarray:
        return np.asarray(vectors, dtype=np.float64) @ self.rotation


def sensor_pose(nusc, sample: dict) -> SensorPose:
    """The LIDAR_TOP pose of a sample (through its ego pose and calibrated sensor)."""
    data = nusc.get("sample_data", sample["data"][LIDAR])
    ego = nusc.get("ego_pose", data["ego_pose_token"])
    sensor = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
    ego_rotation = quaternion_matrix(ego["rotation"])
    return SensorPose(
        origin=np.asarray(ego["translation"], dtype=np.float64) + ego_rotation @ np.asarray(sensor["translation"]),
        rotation=ego_rotation @ quaternion_matrix(sensor["rotation"]),
        ego_yaw=_yaw(ego_rotation),
        time=1e-6 * data["timestamp"],
    )


def _walk(nusc, sample: dict, link: str, steps: int) -> list[dict]:
    """Up to ``steps`` samples along ``prev`` or ``next`` links, nearest first."""
    found = []
    while len(found) < steps and sample[link]:
        sample = nusc.get("sample", sample[link])
        found.append(sample)
    return found


def _ego_history(past: list[np.ndarray], now: np.ndarray, first_future: np.ndarray | None) -> np.ndarray:
    """(5, 2) positions t-2 s .. t, extrapolating before the scene start as VAD does."""
    known = [*reversed(past), now]  # oldest first
    if len(known) >= 2:
        step = known[1] - known[0]
    elif first_future is not None:
        step = first_future - now
    else:
        step = np.zeros(2)
    while len(known) < HISTORY_STEPS + 1:
        known.insert(0, known[0] - step)
    return np.array(known[-(HISTORY_STEPS + 1) :])


def annotation_tracks(nusc, sample: dict, pose: SensorPose) -> dict:
    """The sample's annotations in the LiDAR frame, with their futures over the next 6 key frames.

    Returns categories (N,), boxes (N, 7) [x, y, z, length, width, height, yaw], velocities (N, 2),
    future (N, 6, 2), future_mask (N, 6) and future_yaw (N, 6) (the current yaw where unknown).
    Annotations of categories gptdriver does not know are left out.
    """
    categories, boxes, velocities, futures, masks, yaws = [], [], [], [], [], []
    for token in sample["anns"]:
        annotation = nusc.get("sample_annotation", token)
        category = annotation["category_name"]
        if not is_known(category):
            continue
        centre = pose.to_local(annotation["translation"])
        yaw = _yaw(pose.rotation.T @ quaternion_matrix(annotation["rotation"]))
        width, length, height = annotation["size"]
        velocity = np.nan_to_num(pose.vectors_to_local(np.asarray(nusc.box_velocity(token), dtype=np.float64))[:2])
        future, mask, future_yaw = np.zeros((FUTURE_STEPS, 2)), np.zeros(FUTURE_STEPS, bool), np.full(FUTURE_STEPS, yaw)
        step, following = 0, annotation
        while step < FUTURE_STEPS and following["next"]:
            following = nusc.get("sample_annotation", following["next"])
            future[step] = pose.to_local(following["translation"])[:2]
            future_yaw[step] = _yaw(pose.rotation.T @ quaternion_matrix(following["rotation"]))
            mask[step] = True
            step += 1
        categories.append(category)
        boxes.append([*centre, length, width, height, yaw])
        velocities.append(velocity)
        futures.append(future)
        masks.append(mask)
        yaws.append(future_yaw)
    n = len(categories)
    return {
        "categories": tuple(categories),
        "boxes": np.array(boxes, dtype=np.float64).reshape(n, 7),
        "velocities": np.array(velocities, dtype=np.float64).reshape(n, 2),
        "future": np.array(futures, dtype=np.float64).reshape(n, FUTURE_STEPS, 2),
        "future_mask": np.array(masks, dtype=bool).reshape(n, FUTURE_STEPS),
        "future_yaw": np.array(yaws, dtype=np.float64).reshape(n, FUTURE_STEPS),
    }


def sample_to_frame(
    nusc,
    sample_token: str,
    scene_name: str,
    can: CanState | None,
    prediction: PredictionModel,
    rng: np.random.Generator,
    lane_graph: LaneGraph | None = None,
) -> Frame:
    """The Frame of one sample (see the module docstring); ``can`` is the CAN bus state at the sample,
    ``lane_graph`` the scene's lanes (no map without it)."""
    sample = nusc.get("sample", sample_token)
    pose = sensor_pose(nusc, sample)
    past_poses = [sensor_pose(nusc, s) for s in _walk(nusc, sample, "prev", HISTORY_STEPS)]
    future_poses = [sensor_pose(nusc, s) for s in _walk(nusc, sample, "next", FUTURE_STEPS)]

    future_mask = np.arange(FUTURE_STEPS) < len(future_poses)
    future = np.zeros((FUTURE_STEPS, 2))
    if future_poses:
        local = np.array([pose.to_local(p.origin)[:2] for p in future_poses])
        future[: len(local)] = local
        future[len(local) :] = local[-1]  # pad with the last pose, masked
    history = _ego_history(
        [pose.to_local(p.origin)[:2] for p in past_poses], np.zeros(2), future[0] if future_poses else None
    )

    # Velocity and yaw rate over the last interval; at a scene's first sample, over the next one.
    neighbour = past_poses[0] if past_poses else (future_poses[0] if future_poses else None)
    if neighbour is None:
        velocity, yaw_rate = np.zeros(2), 0.0
    else:
        interval = pose.time - neighbour.time  # negative for the next sample: signs cancel
        velocity = -pose.to_local(neighbour.origin)[:2] / interval
        yaw_rate = float(wrap_angle(pose.ego_yaw - neighbour.ego_yaw)) / interval

    tracks = annotation_tracks(nusc, sample, pose)
    predicted, predicted_mask = prediction.predict(
        tracks["boxes"][:, :2], tracks["velocities"], tracks["future"], tracks["future_mask"], rng
    )
    command = command_from_future(future, future_mask)
    road_map = None
    if lane_graph is not None:
        position, heading = pose.origin[:2], pose.heading
        lane = current_lane(lane_graph, position, heading)
        road_map = road_map_at(lane_graph, position, heading, lane, command)
    observation = Observation(
        token=sample_token,
        scene_id=scene_name,
        source=SOURCE,
        timestamp=1e-6 * sample["timestamp"],
        ego=EgoState(
            history=history,
            velocity=velocity,
            # CAN accelerations are in the vehicle frame (x forward, y left): ours is x right, y forward.
            acceleration=np.array([-can.acceleration[1], can.acceleration[0]]) if can else np.zeros(2),
            yaw_rate=yaw_rate,
            length=EGO_LENGTH_M,
            width=EGO_WIDTH_M,
            can_speed=can.speed if can else None,
            steering_curvature=2.0 * can.steering / WHEELBASE_M if can else None,
        ),
        objects=PerceivedObjects(
            categories=tracks["categories"],
            boxes=tracks["boxes"],
            velocities=tracks["velocities"],
            predicted_future=predicted,
            predicted_mask=predicted_mask,
        ),
        command=command,
        road_map=road_map,
    )
    truth = GroundTruth(
        future=future,
        future_mask=future_mask,
        object_future=tracks["future"],
        object_future_mask=tracks["future_mask"],
        object_future_yaw=tracks["future_yaw"],
    )
    return Frame.build(observation, truth)
