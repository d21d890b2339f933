"""The ego's motion in GPT-Driver's units: metres per 0.5 s step, not metres per second.

The prompt states velocities as distances covered in one 0.5 s step (m/s x 0.5), and acceleration
as the change of that step distance over the last two history steps; the reasoning labeler rolls
the ego forward with the same two numbers (:func:`hypothetical_trajectory`).

The prompt's optional motion hint (not in the paper) is a rollout in SI units from the ego state:
:func:`constant_velocity_rollout`.
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.types import FUTURE_STEPS, FUTURE_TIMES, STEP_SECONDS, EgoState


def step_velocity(ego: EgoState) -> np.ndarray:
    """(2,) vx, vy in metres per 0.5 s, ego frame."""
    return np.asarray(ego.velocity, dtype=np.float64) * STEP_SECONDS


def step_acceleration(ego: EgoState) -> np.ndarray:
    """(2,) change of the per-step displacement between the last two history steps (metres per
    0.5 s, per 0.5 s), ego frame."""
    steps = np.diff(ego.history, axis=0)
    return steps[-1] - steps[-2]


def hypothetical_trajectory(ego: EgoState) -> np.ndarray:
    """(7, 2) where the ego would be at 0, 0.5, .., 3 s if it kept its velocity and acceleration.

    Row 0 is the origin; step k adds the displacement v + (k - 1) a, as GPT-Driver's labeler does.
    Ego frame, metres.
    """
    ramps = np.arange(FUTURE_STEPS, dtype=np.float64)[:, None]
    displacements = step_velocity(ego)[None, :] + ramps * step_acceleration(ego)[None, :]
    return np.vstack([np.zeros((1, 2)), np.cumsum(displacements, axis=0)])


def constant_velocity_rollout(ego: EgoState) -> np.ndarray:
    """(6, 2) ego frame, x right, y forward, metres: the ego velocity vector times 0.5 s .. 3 s."""
    return np.asarray(ego.velocity, dtype=np.float64)[None, :] * FUTURE_TIMES[:, None]


def step_speeds(path: np.ndarray) -> np.ndarray:
    """(K-1,) distances between consecutive points of a (K, 2) path: speeds in metres per step."""
    return np.linalg.norm(np.diff(np.asarray(path, dtype=np.float64), axis=0), axis=1)
