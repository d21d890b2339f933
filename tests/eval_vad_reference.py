"""A plain, per-frame implementation of VAD's ST-P3-style planning metric, for checking gptdriver's.

Written independently from the rules in docs/evaluation.md and VAD's ``PlanningMetric``:
objects are painted with ``cv2.fillPoly`` on 200 x 200 images per future step (column from x, row
from -y, corners rounded), the ego footprint comes from ``skimage.draw.polygon`` once and is shifted
by each waypoint (divided by 0.5 m, truncated, clipped). Loops over frames, steps and objects, as
VAD does. Used by tests/test_eval_vad_exact.py and benchmarks/bench_metrics.py.
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.draw import polygon

from gptdriver.frames.categories import occupancy_class

CELLS = 200
RESOLUTION = np.array([0.5, 0.5], dtype=np.float32)  # VAD keeps these as float32 tensors
START = np.array([-49.75, -49.75], dtype=np.float32)  # first cell centre, x and y
EGO_WIDTH, EGO_LENGTH = 1.85, 4.084


def _corners_in_image(x, y, yaw, length, width) -> np.ndarray:
    to_image = np.array([[1, 0], [0, -1]])
    centre = np.array([[x, y]]).T
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    corners = np.array(
        [[length / 2, -length / 2, -length / 2, length / 2], [width / 2, width / 2, -width / 2, -width / 2]]
    )
    lidar = np.matmul(rotation, corners) + centre
    image = (np.matmul(to_image, lidar) - START[:, None] + RESOLUTION[:, None] / 2.0).T / RESOLUTION
    return np.round(image).astype(np.int32)


def occupancy(frame, classes) -> np.ndarray:
    """(6, 200, 200) occupancy of the frame's ground-truth future boxes of the given classes."""
    grid = np.zeros((6, CELLS, CELLS))
    truth, boxes = frame.truth, frame.objects.boxes
    for t in range(6):
        for i, category in enumerate(frame.objects.categories):
            if not truth.object_future_mask[i, t] or occupancy_class(category) not in classes:
                continue
            x, y = truth.object_future[i, t]
            region = _corners_in_image(x, y, truth.object_future_yaw[i, t], boxes[i, 3], boxes[i, 4])
            cv2.fillPoly(grid[t], [region], 1.0)
    return grid


def _ego_footprint() -> np.ndarray:
    corners = np.array(
        [
            [-EGO_LENGTH / 2.0 + 0.5, EGO_WIDTH / 2.0],
            [EGO_LENGTH / 2.0 + 0.5, EGO_WIDTH / 2.0],
            [EGO_LENGTH / 2.0 + 0.5, -EGO_WIDTH / 2.0],
            [-EGO_LENGTH / 2.0 + 0.5, -EGO_WIDTH / 2.0],
        ]
    )
    corners = (corners - START) / RESOLUTION
    corners[:, [0, 1]] = corners[:, [1, 0]]
    rr, cc = polygon(corners[:, 1], corners[:, 0])
    return np.concatenate([rr[:, None], cc[:, None]], axis=-1)


def box_collisions(trajectory: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(6,) bool per step: does the ego footprint at each waypoint (6, 2) touch an occupied cell?"""
    footprint = _ego_footprint()
    shifted = np.asarray(trajectory, dtype=np.float32).reshape(-1, 1, 2)[:, :, [1, 0]] / RESOLUTION
    cells = shifted + footprint
    rows = np.clip((CELLS - cells[:, :, 0]).astype(np.int32), 0, CELLS - 1)
    cols = np.clip(cells[:, :, 1].astype(np.int32), 0, CELLS - 1)
    return np.array([bool(np.any(grid[t, rows[t], cols[t]])) for t in range(len(rows))])


def step_collisions(frame, trajectory, classes) -> tuple[np.ndarray, np.ndarray]:
    """Per step: (plan collides and the human does not, human collides)."""
    grid = occupancy(frame, classes)
    human = box_collisions(frame.truth.future, grid)
    return box_collisions(trajectory, grid) & ~human, human


def stp3_metrics(frames, trajectories, classes) -> dict:
    """VAD's numbers: per frame, L2 and box collision averaged over the first 2k steps; then over frames."""
    l2 = {k: [] for k in (1, 2, 3)}
    collision = {k: [] for k in (1, 2, 3)}
    for frame, trajectory in zip(frames, trajectories):
        plan_hits, _ = step_collisions(frame, trajectory, classes)
        for seconds in (1, 2, 3):
            steps = 2 * seconds
            errors = [np.hypot(*(trajectory[i] - frame.truth.future[i])) for i in range(steps)]
            l2[seconds].append(sum(errors) / steps)
            collision[seconds].append(plan_hits[:steps].mean())
    return {
        "l2": {f"{k}s": float(np.mean(v)) for k, v in l2.items()},
        "collision": {f"{k}s": 100 * float(np.mean(v)) for k, v in collision.items()},
    }


# ---------------------------------------------------------------------------------------------
# Random nuScenes-like frames and plans that often collide, for the comparisons
# ---------------------------------------------------------------------------------------------

_CATEGORIES = {  # name: (length, width) typical size
    "vehicle.car": (4.6, 1.9),
    "vehicle.truck": (8.0, 2.5),
    "vehicle.bus.rigid": (11.0, 2.9),
    "vehicle.bicycle": (1.7, 0.6),
    "human.pedestrian.adult": (0.7, 0.7),
    "movable_object.barrier": (0.5, 2.0),
    "movable_object.trafficcone": (0.4, 0.4),
}


def random_frames(count: int, objects_per_frame: int, seed: int = 0):
    """Frames with objects all around (some beyond the 50 m grid), turning, with tracks that end."""
    import dataclasses

    from gptdriver.frames.types import Frame
    from gptdriver.testing import make_frame

    rng = np.random.default_rng(seed)
    names = list(_CATEGORIES)
    frames = []
    times = 0.5 * np.arange(1, 7)
    for index in range(count):
        speed = rng.uniform(0.0, 15.0)
        drift = rng.normal(0.0, 0.3)
        future = np.column_stack([drift * times**2, speed * times])
        specs, yaw_rates = [], []
        for _ in range(objects_per_frame):
            name = names[rng.integers(len(names))]
            length, width = np.array(_CATEGORIES[name]) * rng.uniform(0.8, 1.2, 2)
            reach = 30.0 if rng.random() < 0.7 else 60.0
            specs.append(
                {
                    "category": name,
                    "xy": rng.uniform(-reach, reach, 2),
                    "velocity": rng.normal(0.0, 3.0, 2),
                    "size": (length, width),
                    "yaw": rng.uniform(-np.pi, np.pi),
                }
            )
            yaw_rates.append(rng.normal(0.0, 0.3))
        frame = make_frame(token=f"r{seed}-{index}", scene_id=f"s{index}", speed=speed, future=future, objects=specs)
        yaw = np.array([s["yaw"] for s in specs])[:, None] + np.array(yaw_rates)[:, None] * times
        mask = np.ones((objects_per_frame, 6), dtype=bool)
        ends = rng.random(objects_per_frame) < 0.1
        mask[ends] = np.arange(6) < rng.integers(0, 6, ends.sum())[:, None]
        truth = dataclasses.replace(frame.truth, object_future_yaw=yaw, object_future_mask=mask)
        frames.append(Frame.build(frame.observation, truth))
    return frames


def random_plans(frames, seed: int = 0) -> np.ndarray:
    """(F, 6, 2) plans: near the human future, driving at an object, far off the grid or near-stopped."""
    rng = np.random.default_rng(seed)
    plans = []
    for frame in frames:
        kind = rng.integers(4)
        if kind == 0 or len(frame.objects) == 0:
            plan = frame.truth.future + rng.normal(0.0, 1.0, (6, 2))
        elif kind == 1:
            target = rng.integers(len(frame.objects))
            plan = frame.truth.object_future[target] + rng.normal(0.0, 1.5, (6, 2))
        elif kind == 2:
            plan = rng.uniform(-70.0, 70.0, 2) * np.linspace(1 / 6, 1.0, 6)[:, None]
        else:
            plan = rng.normal(0.0, 0.01, (6, 2))
        plans.append(plan)
    return np.array(plans)
