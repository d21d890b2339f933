"""Chat examples: the system, user and assistant messages of one frame, and prompts for planners."""

from __future__ import annotations

from dataclasses import dataclass

from gptdriver.frames.types import Frame, Observation
from gptdriver.language.prompts import PromptEncoder
from gptdriver.language.reasoning import ReasoningConfig, assistant_message
from gptdriver.planners.lm.backend import ChatPrompt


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
