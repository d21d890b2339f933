"""Frames to and from one entry of GPT-Driver's ``cached_nuscenes_info.pkl``.

The cache layout (one dict of numpy arrays per sample token) is described in
``docs/real-data.md`` (GPT-Driver's cache). Two conventions differ from ours and are converted here:

* box sizes are stored as (w, l, h), ours as (length, width, height);
* box yaw follows VAD's stored convention: our heading (CCW from +x) is ``-(yaw + pi/2)``.

The cache holds no future yaw, so future headings repeat the current one, and it holds one future
per agent, which GPT-Driver shows the model as its prediction. By default that future becomes the
Observation's predicted future too, so prompts match GPT-Driver's; pass a prediction model to
replace it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from gptdriver.errors import FrameError
from gptdriver.frames.geometry import wrap_angle
from gptdriver.frames.object_prediction import PredictionModel
from gptdriver.frames.types import (
    FUTURE_STEPS,
    Command,
    EgoState,
    Frame,
    GroundTruth,
    Observation,
    PerceivedObjects,
)

CACHE_KEYS = (
    "gt_boxes",
    "gt_names",
    "gt_agent_fut_trajs",
    "gt_agent_fut_masks",
    "gt_ego_lcf_feat",
    "gt_ego_his_trajs",
    "gt_ego_his_diff",
    "gt_ego_fut_trajs",
    "gt_ego_fut_diff",
    "gt_ego_fut_cmd",
)

# The one-hot order of gt_ego_fut_cmd.
_CACHE_COMMANDS = (Command.RIGHT, Command.LEFT, Command.FORWARD)


def vad_yaw_to_heading(yaw):
    return wrap_angle(-(np.asarray(yaw, dtype=np.float64) + np.pi / 2))


def heading_to_vad_yaw(heading):
    return wrap_angle(-np.asarray(heading, dtype=np.float64) - np.pi / 2)


def _field(entry: Mapping, token: str, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in entry:
        raise FrameError(token, key, "missing from the cache entry")
    try:
        array = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(token, key, "not numeric") from None
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise FrameError(token, key, f"shape {array.shape}, expected {shape}")
    return array


def frame_from_cache_entry(
    token: str,
    entry: Mapping,
    scene_id: str | None = None,
    source: str = "gptdriver-cache",
    timestamp: float = 0.0,
    prediction: PredictionModel | None = None,
    rng: np.random.Generator | None = None,
) -> Frame:
    """Build a validated Frame from one cache entry (a dict of arrays, keyed as in CACHE_KEYS)."""
    if "gt_names" not in entry:
        raise FrameError(token, "gt_names", "missing from the cache entry")
    names = tuple(str(n) for n in np.asarray(entry["gt_names"]).reshape(-1))
    n = len(names)
    boxes_vad = _field(entry, token, "gt_boxes", (n, 7))
    offsets = _field(entry, token, "gt_agent_fut_trajs", (n, 2 * FUTURE_STEPS)).reshape(n, FUTURE_STEPS, 2)
    masks = _field(entry, token, "gt_agent_fut_masks", (n, FUTURE_STEPS)) > 0
    lcf = _field(entry, token, "gt_ego_lcf_feat", (9,))
    history = _field(entry, token, "gt_ego_his_trajs", (5, 2))
    ego_future = _field(entry, token, "gt_ego_fut_trajs", (FUTURE_STEPS + 1, 2))
    command_one_hot = _field(entry, token, "gt_ego_fut_cmd", (3,))

    heading = vad_yaw_to_heading(boxes_vad[:, 6])
    boxes = np.column_stack([boxes_vad[:, :3], boxes_vad[:, 4], boxes_vad[:, 3], boxes_vad[:, 5], heading])
    object_future = boxes[:, None, :2] + np.cumsum(offsets, axis=1)
    # The cache stores no object velocity; GPT-Driver never uses one. Estimate it from the first
    # future step where known, so velocity-based predictions and baselines have something sensible.
    velocities = np.where(masks[:, :1], offsets[:, 0, :] / 0.5, 0.0)

    if prediction is None:
        predicted, predicted_mask = object_future.copy(), masks.copy()
    else:
        predicted, predicted_mask = prediction.predict(
            boxes[:, :2], velocities, object_future, masks, rng or np.random.default_rng(0)
        )

    observation = Observation(
        token=token,
        scene_id=scene_id or token,
        source=source,
        timestamp=timestamp,
        ego=EgoState(
            history=history,
            velocity=lcf[0:2],
            acceleration=lcf[2:4],
            yaw_rate=lcf[4],
            length=lcf[5],
            width=lcf[6],
            can_speed=lcf[7],
            steering_curvature=lcf[8],
        ),
        objects=PerceivedObjects(
            categories=names,
            boxes=boxes,
            velocities=velocities,
            predicted_future=predicted,
            predicted_mask=predicted_mask,
        ),
        command=_CACHE_COMMANDS[int(np.argmax(command_one_hot))],
    )
    truth = GroundTruth(
        future=ego_future[1:],
        future_mask=np.ones(FUTURE_STEPS, dtype=bool),
        object_future=object_future,
        object_future_mask=masks,
        object_future_yaw=np.repeat(heading[:, None], FUTURE_STEPS, axis=1),
    )
    return Frame.build(observation, truth)


def frame_to_cache_entry(frame: Frame) -> dict[str, np.ndarray]:
    """One cache entry (dict of arrays, float32 as in the published file) for a Frame.

    Objects' futures come from the ground truth, as in GPT-Driver's cache.
    """
    ego, objects, truth = frame.ego, frame.objects, frame.truth
    boxes = objects.boxes
    vad_boxes = np.column_stack([boxes[:, :3], boxes[:, 4], boxes[:, 3], boxes[:, 5], heading_to_vad_yaw(boxes[:, 6])])
    # Offsets run from the last *known* position, so that the cumulative sum the reader takes lands
    # on every known waypoint even after a gap in the mask.
    mask = truth.object_future_mask
    known = np.concatenate([boxes[:, None, :2], truth.object_future], axis=1)  # (N, 7, 2)
    last_known = np.maximum.accumulate(
        np.where(np.concatenate([np.ones((len(mask), 1), bool), mask], axis=1), np.arange(FUTURE_STEPS + 1), 0), axis=1
    )
    previous = np.take_along_axis(known, last_known[:, :-1, None], axis=1)
    offsets = (truth.object_future - previous) * mask[..., None]
    ego_future = np.vstack([np.zeros((1, 2)), truth.future])
    one_hot = np.zeros(3)
    one_hot[_CACHE_COMMANDS.index(frame.command)] = 1.0
    lcf = np.array(
        [
            *ego.velocity,
            *ego.acceleration,
            ego.yaw_rate,
            ego.length,
            ego.width,
            ego.can_speed or 0.0,
            ego.steering_curvature or 0.0,
        ]
    )
    f32 = np.float32
    return {
        "gt_boxes": vad_boxes.astype(f32).reshape(-1, 7),
        "gt_names": np.array(list(objects.categories), dtype=str),
        "gt_agent_fut_trajs": offsets.reshape(-1, 2 * FUTURE_STEPS).astype(f32),
        "gt_agent_fut_masks": truth.object_future_mask.astype(f32).reshape(-1, FUTURE_STEPS),
        "gt_ego_lcf_feat": lcf.astype(f32),
        "gt_ego_his_trajs": ego.history.astype(f32),
        "gt_ego_his_diff": np.diff(ego.history, axis=0).astype(f32),
        "gt_ego_fut_trajs": ego_future.astype(f32),
        "gt_ego_fut_diff": np.diff(ego_future, axis=0).astype(f32),
        "gt_ego_fut_cmd": one_hot.astype(f32),
    }
