"""The one data model: Frames, their geometry, and object prediction models."""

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
