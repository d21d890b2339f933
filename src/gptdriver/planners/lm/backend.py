"""Text backends: anything that turns chat prompts into completions.

The language-model planner only needs this: the embedded model, a Hugging Face model, the OpenAI
API and any OpenAI-compatible server all implement :class:`TextBackend`. Our own server wraps a
local backend behind the OpenAI protocol. The values they exchange, :class:`ChatPrompt` and
:class:`Completion`, belong to the language layer (:mod:`gptdriver.language.chat`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from gptdriver.language.chat import ChatPrompt, Completion


class TextBackend(Protocol):
    name: str

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        """One Completion per prompt, in order. ``reasoning`` False asks for the trajectory only."""
