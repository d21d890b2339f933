"""The server's request and response bodies (pydantic), at the HTTP boundary.

Two APIs: the OpenAI chat-completions subset any OpenAI client speaks, and ``/v1/plan``, which
takes an :class:`~gptdriver.frames.types.Observation` as JSON. Shapes and values of an observation
are checked by ``Observation.validated`` (one source of truth), whose error names the field.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gptdriver.dataset.predictions import reflection_record
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_STEPS, Command, EgoState, Observation, PerceivedObjects
from gptdriver.language.chat import ChatPrompt
from gptdriver.safejson import Coordinate

# Objects one observation may hold: nuScenes frames hold up to ~100 within 50 m; a prompt of more
# would not fit a model's context anyway.
MAX_OBJECTS = 256

# --- OpenAI chat completions ------------------------------------------------------------------


class TextPart(BaseModel):
    type: Literal["text"]
    text: str


class ChatMessage(BaseModel):
    role: str
    content: str | list[TextPart]

    def text(self) -> str:
        if isinstance(self.content, str):
            return self.content
        return "".join(part.text for part in self.content)


class ChatCompletionRequest(BaseModel):
    """What OpenAI clients send. The model decodes with its own settings: temperature and
    max_tokens are accepted for compatibility. ``reasoning`` (an extension; send it with the SDK's
    ``extra_body``) False asks the backend for the trajectory only; unset, the server asks the way
    its model was trained."""

    model_config = ConfigDict(extra="ignore")

    model: str
    messages: list[ChatMessage] = Field(min_length=1)
    max_tokens: int | None = Field(default=None, ge=1)
    max_completion_tokens: int | None = Field(default=None, ge=1)
    temperature: float | None = Field(default=None, ge=0, le=2)
    n: int = 1
    stream: bool = False
    reasoning: bool | None = None

    def chat_prompt(self) -> ChatPrompt:
        """The messages as GPT-Driver's prompt: system messages joined, the last user message as the
        question, and earlier user/assistant turns as in-context exemplars.

        Raises ValueError for what the planner cannot take (other roles, no user message last, an
        assistant turn without a user turn before it)."""
        system, turns = [], []
        for index, message in enumerate(self.messages):
            if message.role in ("system", "developer"):
                system.append(message.text())
            elif message.role in ("user", "assistant"):
                turns.append((index, message.role, message.text()))
            else:
                raise ValueError(
                    f"messages[{index}]: role {message.role!r}; this server takes system, user and assistant messages"
                )
        if not turns or turns[-1][1] != "user":
            raise ValueError("messages: the last conversation message must be a user message")
        exemplars, question = [], []
        for index, role, text in turns:
            if role == "user":
                question.append(text)
            elif not question:
                raise ValueError(f"messages[{index}]: an assistant message must follow a user message")
            else:
                exemplars.append(("\n\n".join(question), text))
                question = []
        return ChatPrompt(system="\n\n".join(system), user="\n\n".join(question), exemplars=tuple(exemplars))


class AssistantMessage(BaseModel):
    role: Literal["assistant"] = "assistant"
    content: str


class Choice(BaseModel):
    index: int
    message: AssistantMessage
    finish_reason: Literal["stop", "length"] = "stop"


class Usage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int


class ChatCompletionResponse(BaseModel):
    id: str
    object: Literal["chat.completion"] = "chat.completion"
    created: int
    model: str
    choices: list[Choice]
    usage: Usage


class ModelCard(BaseModel):
    id: str
    object: Literal["model"] = "model"
    created: int
    owned_by: str = "gptdriver"


class ModelList(BaseModel):
    object: Literal["list"] = "list"
    data: list[ModelCard]


# --- /v1/plan ---------------------------------------------------------------------------------


# Every number of an observation is a finite real within 10 km (m, m/s, m/s^2, rad/s alike), never a
# boolean; rows are short lists and object lists hold at most MAX_OBJECTS, so no request is large.
_Row = Annotated[list[Coordinate], Field(max_length=8)]


class EgoStateModel(BaseModel):
    """The ego at time t, ego frame (x right, y forward, metres)."""

    history: list[_Row] = Field(max_length=16, description="(5, 2) positions at t-2 s .. t; the last row is (0, 0)")
    velocity: _Row = Field(description="(2,) vx, vy in m/s")
    acceleration: _Row = Field(description="(2,) ax, ay in m/s^2")
    yaw_rate: Coordinate = Field(description="rad/s, counter-clockwise positive")
    length: Coordinate
    width: Coordinate
    can_speed: Coordinate | None = None
    steering_curvature: Coordinate | None = None


class PerceivedObjectsModel(BaseModel):
    """N perceived objects (N at most MAX_OBJECTS), ego frame; empty lists for none."""

    categories: list[Annotated[str, Field(max_length=64)]] = Field(
        default_factory=list, max_length=MAX_OBJECTS, description="N category names (car, pedestrian, ...)"
    )
    boxes: list[_Row] = Field(
        default_factory=list, max_length=MAX_OBJECTS, description="(N, 7) x, y, z, length, width, height, yaw"
    )
    velocities: list[_Row] = Field(default_factory=list, max_length=MAX_OBJECTS, description="(N, 2) m/s")
    predicted_future: list[Annotated[list[_Row], Field(max_length=16)]] = Field(
        default_factory=list, max_length=MAX_OBJECTS, description="(N, 6, 2) predicted positions at 0.5 s .. 3 s"
    )
    predicted_mask: list[Annotated[list[bool], Field(max_length=16)]] = Field(
        default_factory=list, max_length=MAX_OBJECTS, description="(N, 6) True where known"
    )


class ObservationModel(BaseModel):
    """An :class:`~gptdriver.frames.types.Observation` as JSON."""

    token: Annotated[str, Field(max_length=256)]
    scene_id: Annotated[str, Field(max_length=256)]
    source: Annotated[str, Field(max_length=64)] = "api"
    timestamp: Annotated[float, Field(allow_inf_nan=False)] = 0.0
    ego: EgoStateModel
    objects: PerceivedObjectsModel = Field(default_factory=PerceivedObjectsModel)
    command: Command

    def to_observation(self) -> Observation:
        """The validated Observation; raises FrameError naming the field."""
        n = len(self.objects.categories)
        objects = self.objects

        def rows(values: list, tail: tuple[int, ...], dtype=np.float64):
            # No objects may come as empty lists; give them their (0, ...) shape. Anything else
            # goes to validation as sent, which names the field of a wrong shape or value.
            return np.zeros((0, *tail), dtype=dtype) if not values and not n else values

        return Observation(
            token=self.token,
            scene_id=self.scene_id,
            source=self.source,
            timestamp=self.timestamp,
            ego=EgoState(
                history=self.ego.history,
                velocity=self.ego.velocity,
                acceleration=self.ego.acceleration,
                yaw_rate=self.ego.yaw_rate,
                length=self.ego.length,
                width=self.ego.width,
                can_speed=self.ego.can_speed,
                steering_curvature=self.ego.steering_curvature,
            ),
            objects=PerceivedObjects(
                categories=tuple(objects.categories),
                boxes=rows(objects.boxes, (7,)),
                velocities=rows(objects.velocities, (2,)),
                predicted_future=rows(objects.predicted_future, (FUTURE_STEPS, 2)),
                predicted_mask=rows(objects.predicted_mask, (FUTURE_STEPS,), dtype=bool),
            ),
            command=self.command,
        ).validated()

    @staticmethod
    def from_observation(observation: Observation) -> ObservationModel:
        ego, objects = observation.ego, observation.objects
        return ObservationModel(
            token=observation.token,
            scene_id=observation.scene_id,
            source=observation.source,
            timestamp=observation.timestamp,
            ego=EgoStateModel(
                history=ego.history.tolist(),
                velocity=ego.velocity.tolist(),
                acceleration=ego.acceleration.tolist(),
                yaw_rate=ego.yaw_rate,
                length=ego.length,
                width=ego.width,
                can_speed=ego.can_speed,
                steering_curvature=ego.steering_curvature,
            ),
            objects=PerceivedObjectsModel(
                categories=list(objects.categories),
                boxes=objects.boxes.tolist(),
                velocities=objects.velocities.tolist(),
                predicted_future=objects.predicted_future.tolist(),
                predicted_mask=objects.predicted_mask.tolist(),
            ),
            command=observation.command,
        )


class PlanRequest(BaseModel):
    observation: ObservationModel


class PlanResponse(BaseModel):
    """The planner's answer. trajectory: (6, 2) ego frame, metres, at 0.5 s .. 3 s; None when the
    planner failed on this frame (then ``failure`` says why)."""

    token: str
    valid: bool
    trajectory: list[list[float]] | None
    failure: str | None = None
    meta_action: str | None = None
    notable_objects: list[str] = Field(default_factory=list)
    text: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    latency_s: float | None = None
    # Where the answer collided with a predicted object: what self-reflection did (the predictions file's record).
    reflection: dict | None = None

    @staticmethod
    def from_plan(plan: Plan) -> PlanResponse:
        return PlanResponse(
            token=plan.token,
            valid=plan.valid,
            trajectory=None if plan.trajectory is None else np.asarray(plan.trajectory, dtype=float).tolist(),
            failure=plan.failure,
            meta_action=plan.meta_action,
            notable_objects=list(plan.notable_objects),
            text=plan.text,
            prompt_tokens=plan.prompt_tokens,
            completion_tokens=plan.completion_tokens,
            latency_s=plan.latency_s,
            reflection=None if plan.reflection is None else reflection_record(plan.reflection),
        )


class HealthResponse(BaseModel):
    status: Literal["ok"] = "ok"
    model: str
    backend: str
    planner: bool
    samples: int = 1  # each answer's trajectory is the median of this many samples; 1: greedy
