"""A :class:`~gptdriver.planners.lm.backend.TextBackend` for local causal language models.

The same class serves the embedded model and any Hugging Face causal LM: prompts go through the
tokenizer's chat template (:mod:`gptdriver.planners.lm.templates`), are sorted by length and
decoded in batches (:mod:`gptdriver.planners.lm.generation`), greedily, with the trajectory
constrained unless asked otherwise.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.backend import ChatPrompt, Completion
from gptdriver.planners.lm.generation import DecodeStats, PrefixCache, decode
from gptdriver.planners.lm.templates import prompt_ids, shared_prefix_ids

DEFAULT_MAX_NEW_TOKENS = 384  # free text (reasoning) per answer; the constrained trajectory comes on top
TRAJECTORY_ROOM = 128  # positions kept for the constrained header and trajectory (at most ~100 tokens)


class LocalBackend:
    """Greedy batched generation with a local model.

    model, tokenizer: a ``transformers`` causal LM (in eval mode) and its tokenizer, which must have
        a chat template (see :func:`~gptdriver.planners.lm.templates.ensure_chat_template`).
    batch_size: prompts decoded together.
    constrained: force the trajectory's format (the text always parses); False lets the model write
        freely until it ends its answer.
    max_new_tokens: the budget of free tokens per answer.
    """

    def __init__(
        self,
        model,
        tokenizer,
        *,
        name: str = "local",
        batch_size: int = 32,
        constrained: bool = True,
        max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS,
    ):
        if batch_size < 1:
            raise GptDriverError(f"batch size must be at least 1, got {batch_size}")
        if max_new_tokens < 1:
            raise GptDriverError(f"max new tokens must be at least 1, got {max_new_tokens}")
        self.name = name
        self.model = model
        self.tokenizer = tokenizer
        self.batch_size = batch_size
        self.constrained = constrained
        self.max_new_tokens = max_new_tokens
        self.stats = DecodeStats()  # accumulated over every call, for benchmarks
        self._grammar = None
        self._prefix_cache = PrefixCache()
        self._prefixes: dict[str, list[int]] = {}

    @property
    def grammar(self):
        if self._grammar is None:
            from gptdriver.planners.lm.constrained import TrajectoryGrammar

            self._grammar = TrajectoryGrammar(self.tokenizer)
        return self._grammar

    def weights_changed(self) -> None:
        """Forget the cached prompt prefix (its keys and values came from the old weights)."""
        self._prefix_cache = PrefixCache()

    def max_positions(self) -> int | None:
        return getattr(self.model.config, "max_position_embeddings", None)

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        """One Completion per prompt, in order. A prompt too long for the model gets an ``error``."""
        import torch

        encoded = [prompt_ids(self.tokenizer, prompt) for prompt in prompts]
        completions: list[Completion | None] = [None] * len(prompts)
        budgets = {}  # free tokens each prompt leaves room for
        runnable = []
        for index, ids in enumerate(encoded):
            budget = self._budget(len(ids))
            if budget < 1:
                completions[index] = Completion(
                    text="",
                    prompt_tokens=len(ids),
                    completion_tokens=0,
                    latency_s=0.0,
                    error=f"prompt_too_long: no room for an answer in the model's {self.max_positions()} positions",
                )
            else:
                budgets[index] = budget
                runnable.append(index)
        # Similar lengths together: less padding.
        runnable.sort(key=lambda i: len(encoded[i]))
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.inference_mode():
                for start in range(0, len(runnable), self.batch_size):
                    batch = runnable[start : start + self.batch_size]
                    started = time.perf_counter()
                    budget = min(budgets[i] for i in batch)
                    answers = self._decode([encoded[i] for i in batch], [prompts[i].system for i in batch], reasoning, budget)
                    latency = (time.perf_counter() - started) / len(batch)
                    for index, ids in zip(batch, answers):
                        completions[index] = Completion(
                            text=self.tokenizer.decode(ids, skip_special_tokens=True),
                            prompt_tokens=len(encoded[index]),
                            completion_tokens=len(ids),
                            latency_s=latency,
                        )
        finally:
            self.model.train(was_training)
        return completions

    def _budget(self, prompt_tokens: int) -> int:
        """The free-token budget a prompt of this length leaves (below 1: it does not fit)."""
        limit = self.max_positions()
        if limit is None:
            return self.max_new_tokens
        room = limit - prompt_tokens - (TRAJECTORY_ROOM if self.constrained else 0)
        return min(self.max_new_tokens, room)

    def _decode(self, batch: list[list[int]], systems: list[str], reasoning: bool, budget: int) -> list[list[int]]:
        prefix = None
        if len(set(systems)) == 1:
            candidate = self._prefixes.get(systems[0])
            if candidate is None:
                candidate = self._prefixes[systems[0]] = shared_prefix_ids(self.tokenizer, systems[0])
            # Every prompt must start with it and keep at least one token of its own.
            if candidate and all(len(ids) > len(candidate) and ids[: len(candidate)] == candidate for ids in batch):
                prefix = candidate
        answers, stats = decode(
            self.model,
            self.tokenizer,
            batch,
            grammar=self.grammar if self.constrained else None,
            reasoning=reasoning,
            max_new_tokens=budget,
            prefix=prefix,
            prefix_cache=self._prefix_cache,
        )
        self.stats.add(stats)
        return answers
