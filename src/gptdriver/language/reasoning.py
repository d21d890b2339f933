"""The chain-of-thought labeler: GPT-Driver's rule-made reasoning targets, and the assistant message.

The rules (paper section 3.3, and GPT-Driver's data-generation code):

1. Roll the ego forward at its current velocity and acceleration (metres per 0.5 s, see
   :mod:`gptdriver.language.ego_motion`): a hypothetical trajectory at 0, 0.5, .., 3 s.
2. Of the objects the prompt lists (:mod:`gptdriver.language.visibility`), an object is notable when,
   at some step, its current (step 0) or predicted position lies in the ego's safe zone at that
   step: ahead of the ego (0 < dy < ego half length + object half length + forward margin) and
   beside it by less than ego half width + object half width + lateral margin. Boxes are taken
   axis-aligned (width across, length along), as in GPT-Driver; the first such step is reported.
3. The meta action comes from the human future (:mod:`gptdriver.language.meta_action`).

The assistant message is::

    Thoughts:
     - Notable Objects from Perception: car at (0.50,12.00)
       Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 1.5-second timestep
    Meta Action: MOVE FORWARD WITH A DECELERATION
    Trajectory:
    [(0.00,4.80), (0.00,9.30), (0.00,13.50), (0.00,17.40), (0.00,21.00), (0.00,24.30)]

with `` - Notable Objects from Perception: None`` / ``   Potential Effects from Prediction: None``
when nothing is notable, and the trajectory list alone when reasoning is off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gptdriver.errors import FrameError, GptDriverError
from gptdriver.frames.categories import short_name
from gptdriver.frames.types import STEP_SECONDS, Frame, Observation
from gptdriver.language import formatting
from gptdriver.language.ego_motion import hypothetical_trajectory
from gptdriver.language.meta_action import MetaActionConfig, frame_meta_action
from gptdriver.language.visibility import object_paths, prompt_object_mask

NOTABLE_PREFIX = " - Notable Objects from Perception: "
EFFECT_PREFIX = "   Potential Effects from Prediction: "
META_ACTION_PREFIX = "Meta Action: "
TRAJECTORY_HEADER = "Trajectory:"


@dataclass(frozen=True)
class ReasoningConfig:
    """The labeler's margins (GPT-Driver's values as defaults; metres).

    ego_half_width_m, ego_half_length_m: the ego box GPT-Driver uses (1.85 m x 4.08 m).
    lateral_margin_m, forward_margin_m: the safe zone's extra room beside and ahead of the boxes.
    perception_range_m: objects beyond it are not considered (keep it equal to the prompt's).
    meta_action: the meta-action thresholds.
    """

    ego_half_width_m: float = 0.925
    ego_half_length_m: float = 2.04
    lateral_margin_m: float = 1.0
    forward_margin_m: float = 3.0
    perception_range_m: float = 20.0
    meta_action: MetaActionConfig = field(default_factory=MetaActionConfig)

    def __post_init__(self):
        for name in ("ego_half_width_m", "ego_half_length_m", "perception_range_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise GptDriverError(f"reasoning {name} must be positive, got {value}")
        for name in ("lateral_margin_m", "forward_margin_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise GptDriverError(f"reasoning {name} must be zero or more, got {value}")


@dataclass(frozen=True)
class NotableObject:
    """An object that enters the ego's safe zone. position: (2,) now, ego frame, metres."""

    index: int  # into the Observation's objects
    category: str  # short name, as the prompt shows it
    position: tuple[float, float]
    time_s: float  # the first step (0.0 .. 3.0 s) at which it is in the safe zone

    def perception_text(self) -> str:
        return f"{self.category} at {formatting.point(self.position)}"

    @property
    def effect_text(self) -> str:
        # str(float) as GPT-Driver writes the time: "0.0", "1.5", "3.0".
        return f"within the safe zone of the ego-vehicle at the {self.time_s}-second timestep"


@dataclass(frozen=True)
class Reasoning:
    notable_objects: tuple[NotableObject, ...]
    meta_action: str

    def thoughts_text(self) -> str:
        """The ``Thoughts:`` block and the ``Meta Action:`` line, each line ending in a newline."""
        lines = ["Thoughts:\n"]
        if not self.notable_objects:
            lines += [NOTABLE_PREFIX + "None\n", EFFECT_PREFIX + "None\n"]
        for obj in self.notable_objects:
            lines += [NOTABLE_PREFIX + obj.perception_text() + "\n", EFFECT_PREFIX + obj.effect_text + "\n"]
        lines.append(META_ACTION_PREFIX + self.meta_action + "\n")
        return "".join(lines)


def notable_objects(observation: Observation, config: ReasoningConfig | None = None) -> tuple[NotableObject, ...]:
    """The objects whose current or predicted position enters the ego's safe zone, in object order."""
    config = config or ReasoningConfig()
    objects = observation.objects
    if len(objects) == 0:
        return ()
    ego_path = hypothetical_trajectory(observation.ego)  # (7, 2)
    positions, known = object_paths(objects)  # (N, 7, 2), (N, 7)
    half_width = objects.boxes[:, 4:5] / 2  # across the ego's heading, (N, 1)
    half_length = objects.boxes[:, 3:4] / 2  # along it
    lateral_gap = np.abs(positions[..., 0] - ego_path[None, :, 0])
    ahead = positions[..., 1] - ego_path[None, :, 1]
    in_zone = (
        (lateral_gap < config.ego_half_width_m + half_width + config.lateral_margin_m)
        & (ahead > 0)
        & (ahead < config.ego_half_length_m + half_length + config.forward_margin_m)
        & known
        & prompt_object_mask(objects, config.perception_range_m)[:, None]
    )
    return tuple(
        NotableObject(
            index=int(i),
            category=short_name(objects.categories[i]),
            position=(float(objects.boxes[i, 0]), float(objects.boxes[i, 1])),
            time_s=float(np.argmax(in_zone[i]) * STEP_SECONDS),
        )
        for i in np.flatnonzero(in_zone.any(axis=1))
    )


def label_reasoning(frame: Frame, config: ReasoningConfig | None = None) -> Reasoning:
    """The reasoning target of a frame: notable objects with their effects, and the meta action."""
    config = config or ReasoningConfig()
    return Reasoning(
        notable_objects=notable_objects(frame.observation, config),
        meta_action=frame_meta_action(frame, config.meta_action).text,
    )


def typical_thoughts() -> list[str]:
    """Thoughts as the labels write them, one with no notable object and one with one, for decoders
    that propose the tokens an answer is likely to copy (every meta action is scored apart)."""
    car = NotableObject(index=0, category="car", position=(0.0, 0.0), time_s=0.0)
    return [
        Reasoning((), "").thoughts_text() + TRAJECTORY_HEADER,
        Reasoning((car,), "").thoughts_text() + TRAJECTORY_HEADER,
    ]


def trajectory_text(points: np.ndarray) -> str:
    """The trajectory as the assistant writes it: ``[(x1,y1), ..., (x6,y6)]``."""
    return formatting.point_list(points)


def assistant_message(frame: Frame, reasoning: bool = True, config: ReasoningConfig | None = None) -> str:
    """The fine-tuning target of a frame: thoughts, meta action and the human trajectory, or the
    trajectory alone when ``reasoning`` is False. The human future must be complete."""
    if not np.all(frame.truth.future_mask):
        raise FrameError(frame.token, "truth.future_mask", "the human future is incomplete; no training target")
    trajectory = trajectory_text(frame.truth.future)
    if not reasoning:
        return trajectory
    return label_reasoning(frame, config).thoughts_text() + TRAJECTORY_HEADER + "\n" + trajectory
