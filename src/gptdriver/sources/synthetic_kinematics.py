"""Synthetic kinematics frames: an ego alone on an empty road, for numeracy pretraining.

The language model's error is mostly along the direction of travel: it writes a speed scale a few
per cent off, because it must do ``k x 0.5 x speed`` digit by digit. These frames teach that
arithmetic on its own. Each one is an ego driving with a constant acceleration and a constant yaw
rate (the CTRA model) from 2 s before to 3 s after the frame, so its future follows exactly from the
ego state the prompt states; there are no objects to reason about. Mixed into a corpus with
``gptdriver merge``, they are written, labelled and tokenised like any other frame.

Speeds, accelerations and yaw rates are drawn wider than simulated traffic drives, so the numbers
cover what a real log may hold. A braking ego stops and stays stopped instead of reversing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from gptdriver.dataset.store import write_dataset
from gptdriver.errors import invalid_settings
from gptdriver.frames.geometry import command_from_future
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

SOURCE = "kinematics"
INTEGRATION_STEPS_PER_SAMPLE = 20  # 25 ms Euler steps between the 0.5 s samples: well under a centimetre of error
LATERAL_ACCELERATION_LIMIT_MPS2 = 4.0  # a turn no tyre would hold is not worth learning


class KinematicsConfig(BaseModel):
    """What to draw. Speeds in m/s, accelerations in m/s^2, yaw rates in rad/s."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int = Field(5000, ge=1, description="Frames to write, one scene each.")
    seed: int = Field(0, description="The run's seed; the same seed writes the same frames.")
    max_speed: float = Field(35.0, gt=0, description="Speeds at the frame are drawn uniformly in [0, max_speed].")
    min_acceleration: float = Field(-5.0, le=0, description="Hardest braking drawn.")
    max_acceleration: float = Field(3.0, ge=0, description="Hardest acceleration drawn.")
    max_yaw_rate: float = Field(
        0.5, ge=0, description="Largest |yaw rate| drawn, capped by 4 m/s^2 of lateral acceleration."
    )
    straight_fraction: float = Field(0.5, ge=0, le=1, description="Share of frames driving straight (yaw rate 0).")
    val_fraction: float = Field(0.05, ge=0, lt=1, description="Share of frames in the val split.")

    @model_validator(mode="after")
    def _ordered(self) -> KinematicsConfig:
        if self.min_acceleration > self.max_acceleration:
            raise ValueError("min_acceleration must not exceed max_acceleration")
        return self

    @classmethod
    def from_options(cls, **options) -> KinematicsConfig:
        """Build from user options; a bad one is a one-line GptDriverError naming the field."""
        try:
            return cls(**options)
        except ValidationError as exc:
            raise invalid_settings("kinematics", exc) from None


@dataclass(frozen=True)
class KinematicsDraw:
    """The drawn state of N egos at the frame time.

    speed: (N,) m/s; acceleration: (N,) m/s^2 along track; yaw_rate: (N,) rad/s, CCW positive;
    length, width: (N,) metres.
    """

    speed: np.ndarray
    acceleration: np.ndarray
    yaw_rate: np.ndarray
    length: np.ndarray
    width: np.ndarray


def draw_states(config: KinematicsConfig) -> KinematicsDraw:
    """Draw every frame's ego state at once, from the config's seed alone."""
    rng = np.random.default_rng(config.seed)
    n = config.frames
    speed = rng.uniform(0.0, config.max_speed, n)
    acceleration = rng.uniform(config.min_acceleration, config.max_acceleration, n)
    # A stopped or slow ego cannot turn at max_yaw_rate without sliding: cap by lateral acceleration.
    yaw_limit = np.minimum(config.max_yaw_rate, LATERAL_ACCELERATION_LIMIT_MPS2 / np.maximum(speed, 1e-3))
    turning = rng.random(n) >= config.straight_fraction
    yaw_rate = np.where(turning, rng.uniform(-1.0, 1.0, n) * yaw_limit, 0.0)
    return KinematicsDraw(
        speed=speed,
        acceleration=acceleration,
        yaw_rate=yaw_rate,
        length=rng.uniform(4.2, 5.2, n),
        width=rng.uniform(1.7, 2.1, n),
    )


def ctra_samples(draw: KinematicsDraw) -> tuple[np.ndarray, np.ndarray]:
    """Positions and speeds at -2 s, -1.5 s, .., 3 s under constant turn rate and acceleration.

    Returns positions (N, 11, 2) in the ego frame at the frame time (x right, y forward, metres;
    row 4 is the origin) and speeds (N, 11) in m/s. Time runs backward from the frame for the
    history and forward for the future; in both directions the speed stays at or above zero, so a
    braking ego stops and a history never has the ego reversing.
    """
    n = len(draw.speed)
    dt = STEP_SECONDS / INTEGRATION_STEPS_PER_SAMPLE

    def integrate(samples: int, direction: float) -> tuple[np.ndarray, np.ndarray]:
        position = np.zeros((n, 2))
        heading = np.full(n, np.pi / 2)  # the ego faces +y at the frame
        speed = draw.speed.copy()
        positions, speeds = [], []
        for _ in range(samples):
            for _ in range(INTEGRATION_STEPS_PER_SAMPLE):
                # Midpoint rule on the speed: exact for constant acceleration between clamps.
                next_speed = np.maximum(speed + direction * draw.acceleration * dt, 0.0)
                mean_speed = 0.5 * (speed + next_speed)
                mid_heading = heading + direction * draw.yaw_rate * dt / 2
                position = position + direction * mean_speed[:, None] * dt * np.column_stack(
                    [np.cos(mid_heading), np.sin(mid_heading)]
                )
                heading = heading + direction * draw.yaw_rate * dt
                speed = next_speed
            positions.append(position)
            speeds.append(speed)
        return np.stack(positions, axis=1), np.stack(speeds, axis=1)

    past, past_speed = integrate(HISTORY_STEPS, -1.0)
    future, future_speed = integrate(FUTURE_STEPS, 1.0)
    positions = np.concatenate([past[:, ::-1], np.zeros((n, 1, 2)), future], axis=1)
    speeds = np.concatenate([past_speed[:, ::-1], draw.speed[:, None], future_speed], axis=1)
    return positions, speeds


def kinematics_frames(config: KinematicsConfig) -> list[Frame]:
    """The config's frames, each its own scene, validated."""
    draw = draw_states(config)
    positions, _ = ctra_samples(draw)
    # A stopped ego brakes no further: its acceleration is 0, as a CAN bus would read it.
    along = np.where((draw.speed <= 0) & (draw.acceleration < 0), 0.0, draw.acceleration)
    frames = []
    for index in range(config.frames):
        scene_id = f"{SOURCE}-s{config.seed}-{index:06d}"
        speed, yaw_rate = float(draw.speed[index]), float(draw.yaw_rate[index])
        future = positions[index, HISTORY_STEPS + 1 :]
        ego = EgoState(
            history=positions[index, : HISTORY_STEPS + 1],
            velocity=np.array([0.0, speed]),
            # (-v w, dv/dt): the centripetal and longitudinal parts in the ego frame, as the
            # highway-env source differences them.
            acceleration=np.array([-speed * yaw_rate, along[index]]),
            yaw_rate=yaw_rate,
            length=float(draw.length[index]),
            width=float(draw.width[index]),
            can_speed=speed,
            steering_curvature=yaw_rate / speed if speed > 0.1 else 0.0,
        )
        observation = Observation(
            token=f"{scene_id}-t000",
            scene_id=scene_id,
            source=SOURCE,
            timestamp=0.0,
            ego=ego,
            objects=PerceivedObjects.empty(),
            command=command_from_future(future),
        )
        truth = GroundTruth(
            future=future,
            future_mask=np.ones(FUTURE_STEPS, dtype=bool),
            object_future=np.zeros((0, FUTURE_STEPS, 2)),
            object_future_mask=np.zeros((0, FUTURE_STEPS), dtype=bool),
            object_future_yaw=np.zeros((0, FUTURE_STEPS)),
        )
        frames.append(Frame.build(observation, truth))
    return frames


NO_MAP = "none: kinematics frames are drawn motion states with no road"


def write_kinematics_dataset(config: KinematicsConfig, out: str | Path, *, overwrite: bool = False) -> Path:
    """Write the config's frames as a dataset directory (atomically); returns its path."""
    return write_dataset(
        out,
        kinematics_frames(config),
        source=SOURCE,
        config=config.model_dump(),
        seed=config.seed,
        val_fraction=config.val_fraction,
        overwrite=overwrite,
        extra={"map": NO_MAP},
    )


__all__ = [
    "KinematicsConfig",
    "KinematicsDraw",
    "ctra_samples",
    "draw_states",
    "kinematics_frames",
    "write_kinematics_dataset",
]
