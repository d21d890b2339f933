"""What a highway-env simulation run is: the environment, its traffic, and how frames are made.

:class:`SimulationConfig` holds the user's choices; options left as None take the per-environment
defaults in :data:`ENV_DEFAULTS`, which were tuned so the ego drives in dense, varied traffic
(several vehicles within 30 m on average). :meth:`SimulationConfig.resolved` fills them in and
validates everything, raising :class:`~gptdriver.errors.GptDriverError` with a one-line message.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import PredictionModel, make_prediction_model
from gptdriver.frames.types import FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS

SAMPLE_HZ = round(1 / STEP_SECONDS)  # frames are sampled at 2 Hz
# The shortest scene that yields a frame: 2 s of history before it and 3 s of future after it.
MIN_DURATION_S = (HISTORY_STEPS + FUTURE_STEPS) * STEP_SECONDS


@dataclass(frozen=True)
class EnvDefaults:
    """One environment's highway-env id and the traffic settings used unless the user overrides them.

    lanes: lanes of the main road (None: the layout is fixed and ``--lanes`` does not apply).
    vehicles_count: traffic vehicles at the start (intersection: vehicles placed before the ego arrives).
    vehicles_density: highway-env's ``vehicles_density`` (highway) or a multiplier of the spawn
        probability (intersection); None where the environment has no such knob.
    duration: seconds simulated per scene (a scene ends earlier if the ego leaves the map or crashed).
    """

    gym_id: str
    lanes: int | None
    vehicles_count: int
    vehicles_density: float | None
    duration: float
    max_lanes: int = 6


# The intersection stays on v0: the newer ids' connected-lane neighbour search sees vehicles on the
# entry lane an exit links to as obstacles, and IDM drivers then reverse out of their exit.
ENV_DEFAULTS: dict[str, EnvDefaults] = {
    "highway": EnvDefaults("highway-v0", lanes=4, vehicles_count=50, vehicles_density=1.5, duration=40.0),
    "merge": EnvDefaults("merge-generic-v1", lanes=3, vehicles_count=30, vehicles_density=None, duration=20.0),
    "roundabout": EnvDefaults(
        "roundabout-generic-v1", lanes=2, vehicles_count=20, vehicles_density=None, duration=20.0, max_lanes=3
    ),
    "intersection": EnvDefaults("intersection-v0", lanes=None, vehicles_count=15, vehicles_density=1.0, duration=20.0),
}
ENVIRONMENTS = tuple(ENV_DEFAULTS)


@dataclass(frozen=True)
class SimulationConfig:
    """A simulation run. Fields left None take the environment's defaults (see :meth:`resolved`)."""

    env: str
    scenes: int
    seed: int = 0
    lanes: int | None = None
    vehicles_count: int | None = None
    vehicles_density: float | None = None
    duration: float | None = None
    simulation_frequency: int = 10
    prediction: str = "constant-velocity"
    prediction_noise: float = 0.3
    prediction_miss_rate: float = 0.05
    object_range_m: float = 50.0

    def resolved(self) -> SimulationConfig:
        """A copy with the environment defaults filled in, after checking every field."""
        if self.env not in ENV_DEFAULTS:
            raise GptDriverError(f"unknown environment {self.env!r}; choose one of {', '.join(ENVIRONMENTS)}")
        defaults = ENV_DEFAULTS[self.env]
        if self.scenes <= 0:
            raise GptDriverError(f"--scenes must be positive, got {self.scenes}")
        if self.seed < 0:
            raise GptDriverError(f"--seed must be >= 0, got {self.seed}")
        if self.lanes is not None:
            if defaults.lanes is None:
                raise GptDriverError(f"{self.env} has a fixed road layout; --lanes does not apply")
            if not 1 <= self.lanes <= defaults.max_lanes:
                raise GptDriverError(
                    f"--lanes must be between 1 and {defaults.max_lanes} for {self.env}, got {self.lanes}"
                )
        if self.vehicles_count is not None and self.vehicles_count <= 0:
            raise GptDriverError(f"--vehicles must be positive, got {self.vehicles_count}")
        if self.vehicles_density is not None:
            if defaults.vehicles_density is None:
                raise GptDriverError(f"{self.env} has no vehicle density setting; use --vehicles instead")
            if self.vehicles_density <= 0:
                raise GptDriverError(f"--density must be positive, got {self.vehicles_density}")
        if self.duration is not None and self.duration < MIN_DURATION_S:
            raise GptDriverError(
                f"--duration must be at least {MIN_DURATION_S:g} s (2 s of history + 3 s of future), "
                f"got {self.duration:g}"
            )
        if self.simulation_frequency <= 0 or self.simulation_frequency % SAMPLE_HZ:
            raise GptDriverError(
                f"--simulation-frequency must be a positive multiple of {SAMPLE_HZ} Hz (frames are sampled at "
                f"{SAMPLE_HZ} Hz), got {self.simulation_frequency}"
            )
        if self.object_range_m <= 0:
            raise GptDriverError(f"object range must be positive, got {self.object_range_m}")
        self.prediction_model()  # validates the name, noise and miss rate
        return replace(
            self,
            lanes=self.lanes if self.lanes is not None else defaults.lanes,
            vehicles_count=self.vehicles_count or defaults.vehicles_count,
            vehicles_density=self.vehicles_density or defaults.vehicles_density,
            duration=self.duration or defaults.duration,
        )

    @property
    def gym_id(self) -> str:
        return ENV_DEFAULTS[self.env].gym_id

    @property
    def source(self) -> str:
        """The frames' ``source`` field."""
        return f"highway-env:{self.env}"

    def prediction_model(self) -> PredictionModel:
        return make_prediction_model(self.prediction, self.prediction_noise, self.prediction_miss_rate)

    def as_dict(self) -> dict:
        return asdict(self)
