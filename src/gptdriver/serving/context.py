"""How long a prompt the served model takes, checked before a request reaches the model.

A prompt too long for the model's positions is answered 400 ``context_length_exceeded`` (as
OpenAI and vLLM answer) at once, instead of waiting for a batch and failing there. A prompt far too
long is refused without even being tokenized: no token stands for more than ``max_token_bytes``
bytes of text, so a prompt of more than ``max_prompt_tokens * max_token_bytes`` bytes cannot fit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from gptdriver.language.chat import ChatPrompt


@dataclass(frozen=True)
class PromptBudget:
    """max_prompt_tokens: the longest prompt that leaves the model room to answer.
    count_tokens: a prompt's tokens, as the model sees them.
    max_token_bytes: the most UTF-8 bytes of text one token stands for; None when unknown."""

    max_prompt_tokens: int
    count_tokens: Callable[[ChatPrompt], int]
    max_token_bytes: int | None = None

    def problem(self, prompt: ChatPrompt) -> str | None:
        """Why ``prompt`` is too long (OpenAI's wording), or None when it fits."""
        size = sum(len(message["content"].encode("utf-8")) for message in prompt.messages())
        limit = f"This model's maximum context length is {self.max_prompt_tokens} prompt tokens"
        if self.max_token_bytes is not None and size > self.max_prompt_tokens * self.max_token_bytes:
            return f"{limit}; your messages hold {size} bytes, at least {-(-size // self.max_token_bytes)} tokens"
        tokens = self.count_tokens(prompt)
        if tokens > self.max_prompt_tokens:
            return f"{limit}; your messages resulted in {tokens} tokens"
        return None


def local_prompt_budget(backend) -> PromptBudget | None:
    """The budget of a :class:`~gptdriver.planners.lm.local_backend.LocalBackend` (its tokenizer
    and positions, less the room it keeps for its answer); None when its model has no limit."""
    from gptdriver.planners.lm.local_backend import TRAJECTORY_ROOM
    from gptdriver.planners.lm.templates import prompt_ids

    positions = backend.max_positions()
    if positions is None:
        return None
    tokenizer = backend.tokenizer
    try:
        longest = max(len(token.encode("utf-8")) for token in tokenizer.get_vocab())
    except (AttributeError, TypeError, ValueError):
        longest = None
    # The backend needs one free position besides the trajectory's room (see LocalBackend._budget).
    room = (TRAJECTORY_ROOM if backend.constrained else 0) + 1
    return PromptBudget(positions - room, lambda prompt: len(prompt_ids(tokenizer, prompt)), longest)
