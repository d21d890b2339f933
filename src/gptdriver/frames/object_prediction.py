"""Prediction models: what the planner is told about the objects' futures.

A planner never sees the ground-truth future of an object; it sees one of these predictions,
which carry a realistic error. Each model maps the ground truth a source knows into predicted
positions and masks; sources call it before building a Frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import FUTURE_STEPS, STEP_SECONDS

_STEP_TIMES = STEP_SECONDS * np.arange(1, FUTURE_STEPS + 1)  # (6,) seconds
# A turning prediction is integrated in SUBSTEPS pieces per step (0.05 s), and turns by at most
# MAX_TURN_RAD in all: a car's turn ends (a right angle at a junction, a lane change's swerve), and
# its turn rate now does not say when.
SUBSTEPS = 10
MAX_TURN_RAD = 1.0


@dataclass(frozen=True)
class ObjectMotion:
    """How the objects' motion is changing, where a source tracks them: accelerations (N,) m/s^2,
    each one's rate of change of speed; yaw_rates (N,) rad/s, its rate of change of heading,
    counter-clockwise positive (the same in the world and in the ego frame)."""

    accelerations: np.ndarray
    yaw_rates: np.ndarray


class PredictionModel(Protocol):
    # Whether predict needs ``motion``: only a source that tracks the objects can give it
    # (highway-env), so the others refuse such a model before they start.
    needs_motion: ClassVar[bool]

    def predict(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        gt_future: np.ndarray,
        gt_mask: np.ndarray,
        rng: np.random.Generator,
        motion: ObjectMotion | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """positions (N, 2), velocities (N, 2) m/s, gt_future (N, 6, 2), gt_mask (N, 6), ego frame;
        motion where the source knows it.

        Returns predicted futures (N, 6, 2) and their mask (N, 6).
        """


@dataclass(frozen=True)
class ConstantVelocityPrediction:
    """Extrapolate each object at its current velocity. Known wherever the object is observed."""

    needs_motion: ClassVar[bool] = False

    def predict(self, positions, velocities, gt_future, gt_mask, rng, motion=None):
        positions = np.asarray(positions, dtype=np.float64)
        future = (
            positions[:, None, :] + np.asarray(velocities, dtype=np.float64)[:, None, :] * _STEP_TIMES[None, :, None]
        )
        return future, np.ones(future.shape[:2], dtype=bool)


@dataclass(frozen=True)
class KinematicPrediction:
    """Constant velocity, except that an object slowing down keeps slowing at its current rate
    until it stops; with ``turning``, it also keeps turning at its current yaw rate (by at most
    :data:`MAX_TURN_RAD`).

    Why: the crash constant velocity cannot see coming is a car ahead braking hard, predicted to
    keep its speed until it has stopped; and a car that is turning is predicted off its turn,
    along its tangent (docs/results.md measures both). An object speeding up is extrapolated at its
    current speed, since a car's acceleration fades as it nears the speed it wants, where a brake
    is held.
    """

    turning: bool = False
    needs_motion: ClassVar[bool] = True

    def predict(self, positions, velocities, gt_future, gt_mask, rng, motion=None):
        if motion is None:
            raise GptDriverError(
                "this prediction needs the objects' recent motion (accelerations, yaw rates), which this source "
                "does not give"
            )
        positions = np.asarray(positions, dtype=np.float64)
        velocities = np.asarray(velocities, dtype=np.float64)
        speed = np.hypot(velocities[:, 0], velocities[:, 1])  # (N,) m/s
        braking = np.minimum(np.asarray(motion.accelerations, dtype=np.float64), 0.0)  # (N,) m/s^2, <= 0
        stop_s = np.divide(speed, -braking, out=np.full_like(speed, np.inf), where=braking < 0)

        def travelled(times: np.ndarray) -> np.ndarray:
            """(N, T) metres driven by each of ``times`` (T,) seconds, none after the stop."""
            moving_s = np.minimum(times[None, :], stop_s[:, None])
            return speed[:, None] * moving_s + 0.5 * braking[:, None] * moving_s**2

        if not self.turning:  # a straight line, in closed form
            direction = np.divide(velocities, speed[:, None], out=np.zeros_like(velocities), where=speed[:, None] > 0)
            future = positions[:, None, :] + direction[:, None, :] * travelled(_STEP_TIMES)[..., None]
            return future, np.ones(future.shape[:2], dtype=bool)
        times = (STEP_SECONDS / SUBSTEPS) * np.arange(FUTURE_STEPS * SUBSTEPS + 1)  # (K + 1,) 0 .. 3 s
        # Each piece is driven at its middle's heading.
        middle = 0.5 * (times[1:] + times[:-1])
        turn = np.clip(np.asarray(motion.yaw_rates, dtype=np.float64)[:, None] * middle, -MAX_TURN_RAD, MAX_TURN_RAD)
        heading = np.arctan2(velocities[:, 1], velocities[:, 0])[:, None] + turn  # (N, K)
        pieces = np.diff(travelled(times), axis=1)[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        path = positions[:, None, :] + np.cumsum(pieces, axis=1)  # (N, K, 2) at the end of each piece
        future = path[:, SUBSTEPS - 1 :: SUBSTEPS]  # (N, 6, 2) at 0.5 .. 3 s
        return future, np.ones(future.shape[:2], dtype=bool)


@dataclass(frozen=True)
class NoisyGroundTruthPrediction:
    """Ground truth plus an error that grows with the horizon, and missed objects.

    noise_std_per_second: standard deviation of the position error in metres per second of horizon.
    miss_rate: probability that an object's prediction is missing entirely (mask all False).
    """

    noise_std_per_second: float = 0.3
    miss_rate: float = 0.05
    needs_motion: ClassVar[bool] = False

    def predict(self, positions, velocities, gt_future, gt_mask, rng, motion=None):
        gt_future = np.asarray(gt_future, dtype=np.float64)
        n = gt_future.shape[0]
        noise = rng.normal(size=gt_future.shape) * (self.noise_std_per_second * _STEP_TIMES)[None, :, None]
        missed = rng.random(n) < self.miss_rate
        mask = np.asarray(gt_mask, dtype=bool) & ~missed[:, None]
        future = np.where(mask[..., None], gt_future + noise, 0.0)
        return future, mask


PREDICTION_NAMES = ("constant-velocity", "constant-deceleration", "constant-turn-rate", "noisy-gt")


def make_prediction_model(name: str, noise_std_per_second: float = 0.3, miss_rate: float = 0.05) -> PredictionModel:
    """The prediction model of that name (one of :data:`PREDICTION_NAMES`)."""
    if name == "constant-velocity":
        return ConstantVelocityPrediction()
    if name == "constant-deceleration":
        return KinematicPrediction()
    if name == "constant-turn-rate":
        return KinematicPrediction(turning=True)
    if name == "noisy-gt":
        if noise_std_per_second < 0 or not 0 <= miss_rate <= 1:
            raise GptDriverError("noisy-gt prediction needs noise >= 0 and a miss rate in [0, 1]")
        return NoisyGroundTruthPrediction(noise_std_per_second, miss_rate)
    raise GptDriverError(f"unknown prediction model {name!r}; choose {', '.join(PREDICTION_NAMES)}")


def prediction_without_motion(name: str, noise_std_per_second: float, miss_rate: float, source: str) -> PredictionModel:
    """:func:`make_prediction_model` for a ``source`` that does not track the objects' motion: a
    model that needs it is refused before anything is read."""
    model = make_prediction_model(name, noise_std_per_second, miss_rate)
    if model.needs_motion:
        choices = ", ".join(n for n in PREDICTION_NAMES if not make_prediction_model(n).needs_motion)
        raise GptDriverError(
            f"--prediction {name} needs the objects' recent motion, which {source} does not give; choose {choices}"
        )
    return model
