"""The meta action: a high-level driving decision read from the human future.

GPT-Driver's rules, with speeds in metres per 0.5 s step:

* speed: compare the current speed (the last history step) with the speed at the end of the plan
  (the last future step). Both below 0.5 is ``stop``; only the end below 0.5 is ``a deceleration to
  zero``; a change below 0.5 is ``a constant speed``; otherwise a deceleration (``quick`` when the
  speed more than halves) or an acceleration (``quick`` when it more than doubles).
* behaviour: every future waypoint within 2 m laterally is ``move forward``; else the side of the
  last waypoint decides left or right, ``turn`` beyond 4 m and ``change lane`` up to 4 m.

The text is ``<BEHAVIOUR> WITH <SPEED>`` in capitals (``MOVE FORWARD WITH A CONSTANT SPEED``), or
``STOP`` alone. GPT-Driver's typo "chane lane to left" is written correctly here.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from gptdriver.errors import FrameError, GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.language.ego_motion import step_speeds


class SpeedAction(str, Enum):
    STOP = "stop"
    CONSTANT = "a constant speed"
    ACCELERATION = "an acceleration"
    QUICK_ACCELERATION = "a quick acceleration"
    DECELERATION = "a deceleration"
    QUICK_DECELERATION = "a quick deceleration"
    DECELERATION_TO_ZERO = "a deceleration to zero"


class Behaviour(str, Enum):
    FORWARD = "move forward"
    CHANGE_LANE_LEFT = "change lane to left"
    CHANGE_LANE_RIGHT = "change lane to right"
    TURN_LEFT = "turn left"
    TURN_RIGHT = "turn right"


@dataclass(frozen=True)
class MetaActionConfig:
    """Thresholds of the meta-action rules (GPT-Driver's values as defaults).

    constant_speed_eps: metres per 0.5 s; below it a speed is zero and a change is no change.
    quick_ratio: a speed that changes by more than this factor is quick.
    forward_lateral_m: all waypoints within this lateral offset move forward.
    turn_lateral_m: a final lateral offset beyond this is a turn, up to it a lane change.
    """

    constant_speed_eps: float = 0.5
    quick_ratio: float = 2.0
    forward_lateral_m: float = 2.0
    turn_lateral_m: float = 4.0

    def __post_init__(self):
        for name in ("constant_speed_eps", "quick_ratio", "forward_lateral_m", "turn_lateral_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise GptDriverError(f"meta action {name} must be positive, got {value}")


@dataclass(frozen=True)
class MetaAction:
    speed: SpeedAction
    behaviour: Behaviour | None  # None exactly when the speed is STOP

    @property
    def text(self) -> str:
        if self.behaviour is None:
            return self.speed.value.upper()
        return f"{self.behaviour.value} with {self.speed.value}".upper()

    def __str__(self) -> str:
        return self.text

    @staticmethod
    def from_text(text: str) -> MetaAction | None:
        """Read a meta action back from its text (any case; GPT-Driver's "chane" accepted); None when
        it is not one of the known actions."""
        words = " ".join(str(text).lower().replace("chane lane", "change lane").split())
        if words == SpeedAction.STOP.value:
            return MetaAction(SpeedAction.STOP, None)
        behaviour_text, _, speed_text = words.partition(" with ")
        try:
            speed, behaviour = SpeedAction(speed_text), Behaviour(behaviour_text)
        except ValueError:
            return None
        return None if speed is SpeedAction.STOP else MetaAction(speed, behaviour)


def every_meta_action() -> tuple[MetaAction, ...]:
    """Every meta action the rules can give: STOP, then each behaviour with each moving speed
    (31 in all)."""
    moving = [speed for speed in SpeedAction if speed is not SpeedAction.STOP]
    return (MetaAction(SpeedAction.STOP, None),) + tuple(
        MetaAction(speed, behaviour) for speed in moving for behaviour in Behaviour
    )


def classify_meta_action(history: np.ndarray, future: np.ndarray, config: MetaActionConfig | None = None) -> MetaAction:
    """The meta action of a human future.

    history: (5, 2) ego positions t-2 s .. t (last row the origin); future: (6, 2) positions at
    0.5 s .. 3 s. Ego frame, metres.
    """
    config = config or MetaActionConfig()
    eps, ratio = config.constant_speed_eps, config.quick_ratio
    path = np.vstack([np.zeros((1, 2)), np.asarray(future, dtype=np.float64)])
    current = step_speeds(history)[-1]
    end = step_speeds(path)[-1]
    if current < eps and end < eps:
        return MetaAction(SpeedAction.STOP, None)
    if end < eps:
        speed = SpeedAction.DECELERATION_TO_ZERO
    elif abs(end - current) < eps:
        speed = SpeedAction.CONSTANT
    elif current > end:
        speed = SpeedAction.QUICK_DECELERATION if current > ratio * end else SpeedAction.DECELERATION
    else:
        speed = SpeedAction.QUICK_ACCELERATION if end > ratio * current else SpeedAction.ACCELERATION

    lateral = path[:, 0]
    final = lateral[-1]
    # A path that leaves the 2 m corridor and returns exactly to x = 0 has no side; GPT-Driver raised
    # an error there, here it moves forward.
    if np.all(np.abs(lateral) < config.forward_lateral_m) or final == 0:
        behaviour = Behaviour.FORWARD
    elif final < 0:
        behaviour = Behaviour.TURN_LEFT if -final > config.turn_lateral_m else Behaviour.CHANGE_LANE_LEFT
    else:
        behaviour = Behaviour.TURN_RIGHT if final > config.turn_lateral_m else Behaviour.CHANGE_LANE_RIGHT
    return MetaAction(speed, behaviour)


def frame_meta_action(frame: Frame, config=None) -> MetaAction:
    """The meta action of a frame's human future; the future must be complete.

    ``config`` is a :class:`MetaActionConfig` or a ``ReasoningConfig`` (its ``meta_action`` part).
    """
    if not np.all(frame.truth.future_mask):
        raise FrameError(frame.token, "truth.future_mask", "the human future is incomplete; no meta action")
    config = getattr(config, "meta_action", config)
    return classify_meta_action(frame.ego.history, frame.truth.future, config)


def meta_action(frame: Frame, config=None) -> str:
    """The meta-action text of a frame, e.g. ``MOVE FORWARD WITH A CONSTANT SPEED``."""
    return frame_meta_action(frame, config).text
