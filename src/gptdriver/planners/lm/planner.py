"""The language-model planner: prompt encoder + text backend + parser, behind the Planner interface.

Each Observation becomes GPT-Driver's system and user messages; the backend answers; the parser
reads the trajectory (and the reasoning) back. A frame whose answer does not parse keeps
``trajectory=None`` with the parser's (or the backend's) failure reason, so evaluation counts it
invalid and fills its declared fallback; closed-loop driving uses :meth:`fallback_trajectory`
(constant velocity) for it. Every Plan records the answer's text, token counts and latency.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gptdriver.frames.types import Observation
from gptdriver.language.chat import chat_prompt
from gptdriver.language.parser import parse_output
from gptdriver.language.kinematics import constant_velocity_rollout
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.base import TRANSPORT_FAILURE, Plan, Planner
from gptdriver.planners.lm.backend import PROMPT_TOO_LONG, TextBackend

BACKEND_ERROR = TRANSPORT_FAILURE  # a resumed run retries these frames


class LanguageModelPlanner(Planner):
    """Plans by asking a language model.

    backend: any TextBackend (local model, OpenAI API, an OpenAI-compatible server).
    encoder: how observations become prompts (GPT-Driver's defaults when None).
    reasoning: ask for thoughts and a meta action before the trajectory.
    strict: accept only the exact target format (the parser's strict mode).
    """

    name = "language-model"

    def __init__(
        self,
        backend: TextBackend,
        encoder: PromptEncoder | None = None,
        *,
        reasoning: bool = True,
        strict: bool = False,
        run_dir: Path | None = None,
    ):
        self.backend = backend
        self.encoder = encoder or PromptEncoder()
        self.reasoning = reasoning
        self.strict = strict
        self.run_dir = run_dir

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        prompts = [chat_prompt(o, self.encoder, reasoning=self.reasoning) for o in observations]
        completions = self.backend.complete(prompts, reasoning=self.reasoning)
        plans = []
        for observation, completion in zip(observations, completions, strict=True):
            common = dict(
                token=observation.token,
                text=completion.text,
                prompt_tokens=completion.prompt_tokens,
                completion_tokens=completion.completion_tokens,
                latency_s=completion.latency_s,
            )
            if completion.error is not None:
                # A prompt too long for the model is final; any other backend error is retried by a resumed run.
                final = completion.error.startswith(PROMPT_TOO_LONG)
                failure = completion.error if final else f"{BACKEND_ERROR}: {completion.error}"
                plans.append(Plan(trajectory=None, failure=failure, **common))
                continue
            parsed = parse_output(completion.text, strict=self.strict)
            trajectory = parsed.trajectory
            origin = self.encoder.trajectory_origin(observation)
            if trajectory is not None and origin is not None:
                trajectory = trajectory + origin  # the answer wrote offsets; plans are absolute
            plans.append(
                Plan(
                    trajectory=trajectory,
                    failure=parsed.failure,
                    meta_action=parsed.meta_action,
                    notable_objects=parsed.notable_objects,
                    **common,
                )
            )
        return plans

    @staticmethod
    def fallback_trajectory(observation: Observation) -> np.ndarray:
        """(6, 2) constant velocity from the ego velocity vector (v * t), ego frame, metres: what
        closed-loop driving follows when a plan failed."""
        return constant_velocity_rollout(observation.ego)

    @classmethod
    def from_pretrained(cls, directory: str | Path, decoding=None) -> LanguageModelPlanner:
        """Load a run directory made by ``gptdriver train`` (what the planner registry calls); see
        :func:`gptdriver.planners.spec.load_language_planner`, the loader of every local model spec."""
        from gptdriver.planners.lm.decoding import DecodingConfig
        from gptdriver.planners.spec import load_language_planner

        return load_language_planner(directory, decoding or DecodingConfig())
