"""Text backends: anything that turns chat prompts into completions.

The language-model planner only needs this: the embedded model, a Hugging Face model, the OpenAI
API and any OpenAI-compatible server all implement :class:`TextBackend`. Our own server wraps a
local backend behind the OpenAI protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol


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


class TextBackend(Protocol):
    name: str

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        """One Completion per prompt, in order. ``reasoning`` False asks for the trajectory only."""
