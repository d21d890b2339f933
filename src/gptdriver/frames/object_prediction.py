"""Prediction models: what the planner is told about the objects' futures.

A planner never sees the ground-truth future of an object; it sees one of these predictions,
which carry a realistic error. Each model maps the ground truth a source knows into predicted
positions and masks; sources call it before building a Frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import FUTURE_STEPS, STEP_SECONDS

_STEP_TIMES = STEP_SECONDS * np.arange(1, FUTURE_STEPS + 1)  # (6,) seconds


class PredictionModel(Protocol):
    def predict(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        gt_future: np.ndarray,
        gt_mask: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        """positions (N, 2), velocities (N, 2) m/s, gt_future (N, 6, 2), gt_mask (N, 6), ego frame.

        Returns predicted futures (N, 6, 2) and their mask (N, 6).
        """


@dataclass(frozen=True)
class ConstantVelocityPrediction:
    """Extrapolate each object at its current velocity. Known wherever the object is observed."""

    def predict(self, positions, velocities, gt_future, gt_mask, rng):
        positions = np.asarray(positions, dtype=np.float64)
        future = (
            positions[:, None, :] + np.asarray(velocities, dtype=np.float64)[:, None, :] * _STEP_TIMES[None, :, None]
        )
        return future, np.ones(future.shape[:2], dtype=bool)


@dataclass(frozen=True)
class NoisyGroundTruthPrediction:
    """Ground truth plus an error that grows with the horizon, and missed objects.

    noise_std_per_second: standard deviation of the position error in metres per second of horizon.
    miss_rate: probability that an object's prediction is missing entirely (mask all False).
    """

    noise_std_per_second: float = 0.3
    miss_rate: float = 0.05

    def predict(self, positions, velocities, gt_future, gt_mask, rng):
        gt_future = np.asarray(gt_future, dtype=np.float64)
        n = gt_future.shape[0]
        noise = rng.normal(size=gt_future.shape) * (self.noise_std_per_second * _STEP_TIMES)[None, :, None]
        missed = rng.random(n) < self.miss_rate
        mask = np.asarray(gt_mask, dtype=bool) & ~missed[:, None]
        future = np.where(mask[..., None], gt_future + noise, 0.0)
        return future, mask


PredictionName = Literal["constant-velocity", "noisy-gt"]


def make_prediction_model(name: str, noise_std_per_second: float = 0.3, miss_rate: float = 0.05) -> PredictionModel:
    """The prediction model of that name (``constant-velocity`` or ``noisy-gt``)."""
    if name == "constant-velocity":
        return ConstantVelocityPrediction()
    if name == "noisy-gt":
        if noise_std_per_second < 0 or not 0 <= miss_rate <= 1:
            raise GptDriverError("noisy-gt prediction needs noise >= 0 and a miss rate in [0, 1]")
        return NoisyGroundTruthPrediction(noise_std_per_second, miss_rate)
    raise GptDriverError(f"unknown prediction model {name!r}; choose constant-velocity or noisy-gt")
