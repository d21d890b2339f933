"""The prompt encoder: an Observation as GPT-Driver's system and user messages.

The system message is the same for every frame: the planner's role, the coordinate system, the
inputs and the output format (in a ``full`` and a ``short`` variant, or a file of your own). The
user message describes one frame, in exactly the layout of GPT-Driver's data-generation code::

    (an empty first line)
    Perception and Prediction:
     - car at (1.20,8.50), moving to (1.25,20.10).
     - pedestrian at (-6.00,3.10), moving to unknown location.
    Ego-States:
     - Velocity (vx,vy): (0.00,4.20)
     - Heading Angular Velocity (v_yaw): (0.01)
     - Acceleration (ax,ay): (0.00,0.00)
     - Can Bus: (0.10,0.35)
     - Heading Speed: (4.18)
     - Steering: (0.00)
    Historical Trajectory (last 2 seconds): [(0.00,-16.80), (0.00,-12.60), (0.00,-8.40), (0.00,-4.20)]
    Mission Goal: FORWARD

Velocities are metres per 0.5 s (m/s x 0.5), acceleration the change of the step displacement over
the last two history steps, the heading angular velocity rad/s, steering the curvature (1/m). Sources
without a CAN bus show 0.00 for the CAN-bus fields, as the cache does.

``PromptConfig(map_section=True)`` (``--map``, not in the paper) adds a short map section before the
mission goal, in the same style::

    Map:
     - Route Lane-Following (next 3 seconds): [(0.00,4.20), ..., (0.90,25.10)]
     - Adjacent Lanes (lateral offsets): [-3.50, 3.50]

the 6 waypoints of driving at the current speed along the route's centreline, and the x offsets of
the centrelines of the nearest lane on each side that runs the ego's way (negative: left; a side
without one is left out). A frame without a map, or without a route, says ``unknown``.

``PromptConfig(memory_k=K)`` (``--memory K``, not in the paper; Agent-Driver's experience memory)
adds the K most similar past scenes, nearest first, and what the human drove there::

    Experience Memory:
     - A similar past scene: the human drove [(0.00,4.10), ..., (0.10,24.90)] (MOVE FORWARD WITH A CONSTANT SPEED)

The encoder then needs ``experiences``: a function of (observation, K) giving K (future, meta
action) pairs, the future (6, 2) in the ego frame, metres (an
:class:`~gptdriver.planners.memory.ExperienceMemory`'s ``experiences``).

``PromptConfig(proposal=NAME)`` (``--proposal NAME``, not in the paper; Agent-Driver's neural tools)
adds the trajectory a learned planner proposes for the frame, for the model to copy or correct::

    Learned Proposal (next 3 seconds): [(0.00,4.15), ..., (0.20,25.00)]

The encoder then needs ``proposals``: a function of the observation giving that (6, 2) trajectory
in the ego frame, metres, or None where the planner failed (written ``unknown``); a
:class:`~gptdriver.planners.proposal.ProposalTool` is one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.categories import short_name
from gptdriver.frames.roadmap import nearest_adjacent_lanes, route_rollout
from gptdriver.frames.types import FUTURE_TIMES, STEP_SECONDS, Observation
from gptdriver.language import formatting
from gptdriver.language.ego_motion import (
    constant_velocity_rollout,
    step_acceleration,
    step_velocity,
)
from gptdriver.language.visibility import prompt_object_mask

SystemVariant = Literal["full", "short"]
SYSTEM_VARIANTS: tuple[str, ...] = ("full", "short")

MAP_SECTION = "Map:"
MEMORY_SECTION = "Experience Memory:"
PROPOSAL_SECTION = "Learned Proposal (next 3 seconds):"
MISSION_GOAL_SECTION = "Mission Goal:"
# Section headers of the user message, in order (the token inspector splits on them; the map
# section is there only with --map, the memory only with --memory, the proposal with --proposal).
USER_SECTIONS: tuple[str, ...] = (
    "Perception and Prediction:",
    "Ego-States:",
    "Historical Trajectory (last 2 seconds):",
    MAP_SECTION,
    MEMORY_SECTION,
    PROPOSAL_SECTION,
    MISSION_GOAL_SECTION,
)
# (observation, k) -> k (future (6, 2) ego frame metres, meta-action text) pairs, nearest first.
Experiences = Callable[[Observation, int], Sequence[tuple[np.ndarray, str]]]
# observation -> the (6, 2) trajectory a learned planner proposes (ego frame, metres), None if it failed.
Proposals = Callable[[Observation], "np.ndarray | None"]

_ROLE = (
    "**Autonomous Driving Planner**\n"
    "Role: You are the decision-making brain of a self-driving car. Plan where the car drives over the "
    "next 3 seconds, safely and without touching any other road user.\n"
)

_CONTEXT = (
    "\nContext\n"
    "- Coordinates: you are at (0,0). The y-axis points forward along your heading; the x-axis is "
    "perpendicular to it, pointing to your right. Distances are in metres.\n"
    "- Objective: a 3-second plan of 6 waypoints, one for every 0.5 seconds.\n"
)

_INPUTS = (
    "\nInputs\n"
    "1. Perception and Prediction: the objects around you, where each is now and where it is "
    "predicted to be.{unknown_note}\n"
    "2. Ego-States: your velocity, heading angular velocity, acceleration, CAN-bus readings, heading "
    "speed and steering; velocities are metres per 0.5 seconds.\n"
    "3. Historical Trajectory: your path over the last 2 seconds, as 4 waypoints.\n"
    "4. Mission Goal: the direction of your route for the next 3 seconds (LEFT, RIGHT or FORWARD).\n"
)

_MAP_INPUT = (
    "{number}. Map: where following your route's lane at your current speed takes you in 3 seconds, and the "
    "lateral offsets of the nearest lanes beside you (negative: left).\n"
)

_MEMORY_INPUT = (
    "{number}. Experience Memory: the past scenes most similar to yours and the trajectory the human drove "
    "in each, for reference.\n"
)

_PROPOSAL_INPUT = (
    "{number}. Learned Proposal: the trajectory a learned planner proposes for this scene; often close, "
    "for you to keep or correct.\n"
)

_TASK_REASONING = (
    "\nTask\n"
    "- Thoughts: pick out the objects that matter and how their predicted motion could affect you.\n"
    "- Meta Action: decide how you will drive, from your analysis.\n"
    "- Trajectory: plan 6 new waypoints for a safe and feasible 3-second route.\n"
)

_TASK_TRAJECTORY = "\nTask\n- Trajectory: plan 6 new waypoints for a safe and feasible 3-second route.\n"

_OUTPUT_REASONING_FULL = (
    "\nOutput\n"
    "- Thoughts:\n"
    "  - Notable Objects\n"
    "    Potential Effects\n"
    "- Meta Action\n"
    "- Trajectory (the most important part):\n"
    "  - [(x1,y1), (x2,y2), ... , (x6,y6)]\n"
)

_OUTPUT_REASONING_SHORT = (
    "\nOutput\n"
    "- Thoughts: the notable objects and their potential effects, from perception and prediction.\n"
    "- Meta Action\n"
    "- Trajectory (the most important part): 6 waypoints, one every 0.5 seconds\n"
    "  - [(x1,y1), (x2,y2), ... , (x6,y6)]\n"
)

_OUTPUT_TRAJECTORY = (
    "\nOutput\n- Trajectory only: 6 waypoints, one every 0.5 seconds\n  - [(x1,y1), (x2,y2), ... , (x6,y6)]\n"
)

_UNKNOWN_NOTE = " (UN,UN) marks a predicted position that is unknown."


@dataclass(frozen=True)
class PromptConfig:
    """How frames become prompts.

    perception_range_m: objects with any coordinate beyond this (now or predicted) are left out.
    full_prediction: list all 6 predicted positions of each object instead of the last one.
    system_variant: ``full`` (role, context, inputs, task, output) or ``short`` (role and output).
    system_prompt_path: a text file that replaces the system message entirely.
    motion_hint: add the ego's constant-velocity rollout (6 waypoints) to the user message. Not in
        the paper: a lever for small models, which then correct numbers they can copy instead of
        doing k x 0.5 x speed digit by digit. Off by default, so prompts stay GPT-Driver's.
    map_section: add the map section (the route's lane-following rollout and the adjacent lanes'
        offsets; see the module docstring). Not in the paper; off by default.
    memory_k: add this many past scenes from an experience memory (see the module docstring); 0,
        the default, adds none.
    proposal: add the trajectory this learned planner proposes (a baseline's name, e.g. ``ego-mlp``;
        see the module docstring); None, the default, adds none.
    """

    perception_range_m: float = 20.0
    full_prediction: bool = False
    system_variant: SystemVariant = "full"
    system_prompt_path: Path | None = None
    motion_hint: bool = False
    map_section: bool = False
    memory_k: int = 0
    proposal: str | None = None

    def __post_init__(self):
        if not np.isfinite(self.perception_range_m) or self.perception_range_m <= 0:
            raise GptDriverError(f"perception range must be a positive number of metres, got {self.perception_range_m}")
        if self.system_variant not in SYSTEM_VARIANTS:
            raise GptDriverError(f"unknown system prompt variant {self.system_variant!r}; choose full or short")
        if self.system_prompt_path is not None:
            object.__setattr__(self, "system_prompt_path", Path(self.system_prompt_path))
        if not isinstance(self.memory_k, int) or self.memory_k < 0:
            raise GptDriverError(f"the memory section holds 0 or more past scenes, got {self.memory_k!r}")
        if self.proposal is not None and (not isinstance(self.proposal, str) or not self.proposal):
            raise GptDriverError(f"the proposal section names a learned planner, got {self.proposal!r}")


class PromptEncoder:
    """Writes the system message and per-frame user messages for one :class:`PromptConfig`.

    experiences: where the memory section's past scenes come from; required when ``memory_k`` > 0.
    proposals: where the proposal section's trajectory comes from; required with ``proposal``.
    """

    def __init__(
        self,
        config: PromptConfig | None = None,
        experiences: Experiences | None = None,
        proposals: Proposals | None = None,
    ):
        self.config = config or PromptConfig()
        self._custom_system = _read_system_prompt(self.config.system_prompt_path)
        if self.config.memory_k and experiences is None:
            raise GptDriverError("the memory section needs an experience memory to read past scenes from")
        if self.config.proposal and proposals is None:
            raise GptDriverError(f"the proposal section needs a fitted {self.config.proposal} to propose trajectories")
        self.experiences = experiences
        self.proposals = proposals

    def system_message(self, reasoning: bool = True) -> str:
        """The fixed context. ``reasoning`` False describes the trajectory-only output."""
        if self._custom_system is not None:
            return self._custom_system
        if self.config.system_variant == "short":
            output = _OUTPUT_REASONING_SHORT if reasoning else _OUTPUT_TRAJECTORY
            return _ROLE + output
        unknown_note = _UNKNOWN_NOTE if self.config.full_prediction else ""
        task = _TASK_REASONING if reasoning else _TASK_TRAJECTORY
        output = _OUTPUT_REASONING_FULL if reasoning else _OUTPUT_TRAJECTORY
        extra_inputs = [
            text
            for text, on in (
                (_MAP_INPUT, self.config.map_section),
                (_MEMORY_INPUT, self.config.memory_k),
                (_PROPOSAL_INPUT, self.config.proposal),
            )
            if on
        ]
        inputs = _INPUTS.format(unknown_note=unknown_note) + "".join(
            text.format(number=number) for number, text in enumerate(extra_inputs, start=5)
        )
        return _ROLE + _CONTEXT + inputs + task + output

    def user_message(self, observation: Observation) -> str:
        """The description of one frame (perception and prediction, ego states, history, goal)."""
        return "\n" + "".join(
            [
                self._perception_section(observation),
                _ego_section(observation),
                _history_section(observation),
                _motion_hint_section(observation) if self.config.motion_hint else "",
                map_section(observation) if self.config.map_section else "",
                self._memory_section(observation) if self.config.memory_k else "",
                self._proposal_section(observation) if self.config.proposal else "",
                f"{MISSION_GOAL_SECTION} {observation.command.value}\n",
            ]
        )

    def _memory_section(self, observation: Observation) -> str:
        assert self.experiences is not None  # the constructor demands them when memory_k > 0
        lines = [
            f"{MEMORY_LINE} {formatting.point_list(future)} ({action})\n"
            for future, action in self.experiences(observation, self.config.memory_k)
        ]
        return f"{MEMORY_SECTION}\n" + "".join(lines)

    def _proposal_section(self, observation: Observation) -> str:
        assert self.proposals is not None  # the constructor demands them with a proposal
        proposal = self.proposals(observation)
        return f"{PROPOSAL_SECTION} {'unknown' if proposal is None else formatting.point_list(proposal)}\n"

    def _perception_section(self, observation: Observation) -> str:
        objects = observation.objects
        lines = [USER_SECTIONS[0] + "\n"]
        for i in np.flatnonzero(prompt_object_mask(objects, self.config.perception_range_m)):
            name = short_name(objects.categories[i])
            here = formatting.point(objects.boxes[i, :2])
            future, known = objects.predicted_future[i], objects.predicted_mask[i]
            if self.config.full_prediction:
                steps = ", ".join(formatting.point(p) if k else "(UN,UN)" for p, k in zip(future, known))
                lines.append(f" - {name} at {here}. Future trajectory: [{steps}]\n")
            elif known[-1]:
                lines.append(f" - {name} at {here}, moving to {formatting.point(future[-1])}.\n")
            else:
                lines.append(f" - {name} at {here}, moving to unknown location.\n")
        return "".join(lines)


def _ego_section(observation: Observation) -> str:
    ego = observation.ego
    n, point = formatting.number, formatting.point
    can_bus = ego.acceleration
    heading_speed = (ego.can_speed or 0.0) * STEP_SECONDS
    return (
        f"{USER_SECTIONS[1]}\n"
        f" - Velocity (vx,vy): {point(step_velocity(ego))}\n"
        f" - Heading Angular Velocity (v_yaw): ({n(ego.yaw_rate)})\n"
        f" - Acceleration (ax,ay): {point(step_acceleration(ego))}\n"
        f" - Can Bus: {point(can_bus)}\n"
        f" - Heading Speed: ({n(heading_speed)})\n"
        f" - Steering: ({n(ego.steering_curvature or 0.0)})\n"
    )


def _history_section(observation: Observation) -> str:
    # The 4 past waypoints (t-2 s .. t-0.5 s); the current position (0, 0) is left out.
    return f"{USER_SECTIONS[2]} {formatting.point_list(observation.ego.history[:-1])}\n"


MOTION_HINT_SECTION = "Constant-Velocity Rollout (next 3 seconds):"


def _motion_hint_section(observation: Observation) -> str:
    rollout = constant_velocity_rollout(observation.ego)
    return f"{MOTION_HINT_SECTION} {formatting.point_list(rollout)}\n"


MEMORY_LINE = " - A similar past scene: the human drove"
ROUTE_LINE = " - Route Lane-Following (next 3 seconds):"
ADJACENT_LINE = " - Adjacent Lanes (lateral offsets):"


def map_section(observation: Observation) -> str:
    """The ``--map`` section of one frame (see the module docstring)."""
    road_map = observation.road_map
    if road_map is None:
        return f"{MAP_SECTION} unknown\n"
    speed = float(np.hypot(*observation.ego.velocity))
    rollout = route_rollout(road_map, speed, FUTURE_TIMES)
    route = "unknown" if rollout is None else formatting.point_list(rollout)
    offsets = ", ".join(formatting.number(x) for x in nearest_adjacent_lanes(road_map) if x is not None)
    return f"{MAP_SECTION}\n{ROUTE_LINE} {route}\n{ADJACENT_LINE} [{offsets}]\n"


def _read_system_prompt(path: Path | None) -> str | None:
    if path is None:
        return None
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise GptDriverError(f"{path}: system prompt file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GptDriverError(f"{path}: cannot read the system prompt ({exc})") from None
    if not text.strip():
        raise GptDriverError(f"{path}: the system prompt file is empty")
    return text
