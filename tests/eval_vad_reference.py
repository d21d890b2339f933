"""A plain, per-frame implementation of VAD's ST-P3-style planning metric, for checking gptdriver's.

Written independently from the rules in shared/reference/metrics.md and VAD's ``PlanningMetric``:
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
