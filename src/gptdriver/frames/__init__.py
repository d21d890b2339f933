"""The one data model: Frames, the Plans that answer them (:mod:`.plan`), their geometry, and the
object prediction models (:mod:`.object_prediction`)."""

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

__all__ = [
    "FUTURE_STEPS",
    "HISTORY_STEPS",
    "STEP_SECONDS",
    "Command",
    "EgoState",
    "Frame",
    "GroundTruth",
    "Observation",
    "PerceivedObjects",
]
