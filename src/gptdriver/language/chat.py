"""Chat examples: the system, user and assistant messages of one frame, and prompts for planners.

:class:`ChatPrompt` (a request) and :class:`Completion` (a model's answer) are what every text
backend exchanges (:mod:`gptdriver.planners.lm.backend`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gptdriver.frames.types import Frame, Observation
from gptdriver.language.prompts import PromptEncoder
from gptdriver.language.reasoning import ReasoningConfig, assistant_message


@dataclass(frozen=True)
class ChatPrompt:
    """One request: a system message and a user message (GPT-Driver's two-part prompt).

    ``exemplars`` are solved (user, assistant) pairs shown before the question, for in-context
    learning; fine-tuned use leaves them empty. Backends render :meth:`messages`, so exemplars reach
    every backend the same way.
    """

    system: str
    user: str
    exemplars: tuple[tuple[str, str], ...] = ()

    def messages(self) -> list[dict[str, str]]:
        messages = [{"role": "system", "content": self.system}]
        for user, assistant in self.exemplars:
            messages += [{"role": "user", "content": user}, {"role": "assistant", "content": assistant}]
        return messages + [{"role": "user", "content": self.user}]

    def followed_up(self, answer: str, question: str) -> ChatPrompt:
        """The conversation continued: this prompt, the model's ``answer`` and a new user ``question``
        (a second turn, as self-reflection asks). Its :meth:`messages` are system, exemplars, this
        user message, the answer and the question."""
        return ChatPrompt(system=self.system, user=question, exemplars=(*self.exemplars, (self.user, answer)))


# A Completion error starting with this is final: the prompt does not fit the model, and asking
# again cannot help. Any other error is a request that failed on its way (see Plan.transport_failed).
PROMPT_TOO_LONG = "prompt_too_long"


@dataclass(frozen=True)
class Completion:
    """The model's answer to one prompt, with what it cost."""

    text: str
    prompt_tokens: int
    completion_tokens: int
    latency_s: float
    error: str | None = None  # set when the backend gave up on this prompt (after its retries)
    # Other trajectories the decoder wrote on the way to this answer, labelled (the other likely
    # meta actions' when weighing, each sample's when sampling): (label, (6, 2) ego frame metres).
    alternatives: tuple[tuple[str, np.ndarray], ...] = ()


@dataclass(frozen=True)
class ChatExample:
    """One fine-tuning example (or one prompt with its expected answer)."""

    system: str
    user: str
    assistant: str

    def messages(self) -> list[dict[str, str]]:
        """OpenAI-style chat messages: system, user, assistant."""
        return [*self.prompt().messages(), {"role": "assistant", "content": self.assistant}]

    def prompt(self) -> ChatPrompt:
        """The request half, without the answer."""
        return ChatPrompt(system=self.system, user=self.user)


def chat_prompt(observation: Observation, encoder: PromptEncoder, reasoning: bool = True) -> ChatPrompt:
    """What a language-model planner sends for one Observation."""
    return ChatPrompt(system=encoder.system_message(reasoning=reasoning), user=encoder.user_message(observation))


def build_chat(
    frame: Frame,
    encoder: PromptEncoder,
    reasoning: bool = True,
    reasoning_config: ReasoningConfig | None = None,
) -> ChatExample:
    """The prompt of a frame and its target answer (the human trajectory, with reasoning unless
    ``reasoning`` is False). Raises FrameError when the frame's human future is incomplete.

    Without ``reasoning_config`` the labeler uses GPT-Driver's margins and the encoder's perception
    range, so it never names an object the prompt left out."""
    if reasoning_config is None:
        reasoning_config = ReasoningConfig(perception_range_m=encoder.config.perception_range_m)
    prompt = chat_prompt(frame.observation, encoder, reasoning=reasoning)
    return ChatExample(
        system=prompt.system,
        user=prompt.user,
        assistant=assistant_message(frame, reasoning=reasoning, config=reasoning_config),
    )
