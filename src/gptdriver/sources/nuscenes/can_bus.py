"""The nuScenes CAN bus expansion, where it is present: speed, acceleration and steering at a sample.

The expansion is optional. Without its ``can_bus/`` folder, or for scenes it has no messages for
(the devkit's blacklist, or files missing), the state is None and frames get no CAN fields.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class CanState:
    """CAN bus readings nearest in time to a sample.

    speed: longitudinal speed, m/s. acceleration: (2,) m/s^2 in the vehicle frame (x forward, y left).
    steering: steering wheel angle, radians (positive left).
    """

    speed: float
    acceleration: np.ndarray
    steering: float


class CanBus:
    """Per-scene CAN messages through the devkit's ``NuScenesCanBus``, loaded once per scene."""

    def __init__(self, root: str | Path):
        from nuscenes.can_bus.can_bus_api import NuScenesCanBus

        self._api = NuScenesCanBus(dataroot=str(root))
        self._scenes: dict[str, tuple | None] = {}

    @staticmethod
    def available(root: str | Path) -> bool:
        return (Path(root) / "can_bus").is_dir()

    def _messages(self, scene_name: str):
        """((pose utimes, pose messages), (steer utimes, steer messages)) of a scene, or None."""
        if scene_name not in self._scenes:
            try:
                streams = [
                    self._api.get_messages(scene_name, name, print_warnings=False)
                    for name in ("pose", "steeranglefeedback")
                ]
            except Exception:  # the devkit raises a bare Exception for scenes without CAN data
                self._scenes[scene_name] = None
            else:
                self._scenes[scene_name] = (
                    tuple((np.array([m["utime"] for m in stream]), stream) for stream in streams)
                    if all(streams)
                    else None
                )
        return self._scenes[scene_name]

    def state(self, scene_name: str, utime: int) -> CanState | None:
        """The readings nearest to ``utime`` (microseconds), or None without CAN data for the scene."""
        messages = self._messages(scene_name)
        if messages is None:
            return None
        pose, steer = (_nearest(times, stream, utime) for times, stream in messages)
        return CanState(
            speed=float(pose["vel"][0]),
            acceleration=np.asarray(pose["accel"][:2], dtype=np.float64),
            steering=float(steer["value"]),
        )


def _nearest(times: np.ndarray, messages: list[dict], utime: int) -> dict:
    """The message closest in time; ``times`` ascending."""
    index = int(np.searchsorted(times, utime))
    candidates = [i for i in (index - 1, index) if 0 <= i < len(times)]
    return messages[min(candidates, key=lambda i: abs(int(times[i]) - utime))]
