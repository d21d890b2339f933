"""A :class:`~gptdriver.planners.lm.backend.TextBackend` for local causal language models.

The same class serves the embedded model and any Hugging Face causal LM: prompts go through the
tokenizer's chat template (:mod:`gptdriver.planners.lm.templates`), are sorted by length and
decoded in batches (:mod:`gptdriver.planners.lm.generation`), greedily, with the trajectory
constrained unless asked otherwise.

With ``DecodingConfig.samples`` K > 1, each answer
keeps its greedy reasoning and writes the coordinate-wise median of K sampled trajectories: the
model's per-token choices are a mode, not an estimate of where the car will be, and a median of
samples is a better estimate (docs/models.md has what it measured).

With ``DecodingConfig.weigh_meta_actions`` (the default), an answer's greedy thoughts are followed by every likely
meta action in turn, and the answer writes the mean of their trajectories weighted by the model's
belief in each (:mod:`gptdriver.planners.lm.meta_mixture`).

Each Completion also carries the trajectories the decoder wrote on the way (each likely meta
action's, each sample's) as ``alternatives``: the candidates self-reflection chooses from
(:mod:`gptdriver.planners.reflection`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from gptdriver.language import formatting
from gptdriver.language.chat import ChatPrompt, Completion
from gptdriver.language.consensus import median_answer
from gptdriver.language.parser import parse_output
from gptdriver.language.reasoning import typical_thoughts
from gptdriver.planners.lm import meta_mixture
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.generation import (
    DecodeStats,
    MetaActionWeighing,
    PrefixCache,
    WeighedAnswer,
    decode,
)
from gptdriver.planners.lm.templates import prompt_ids, shared_prefix_ids, text_ids

# Below this size a model's operations are too small to split over CPU threads: decoding runs on
# one (see gptdriver.planners.workers for why, and for using the other cores).
SMALL_MODEL_PARAMETERS = 50_000_000
TRAJECTORY_ROOM = 128  # positions kept for the constrained header and trajectory (at most ~100 tokens)


class LocalBackend:
    """Greedy batched generation with a local model.

    model, tokenizer: a ``transformers`` causal LM (in eval mode) and its tokenizer, which must have
        a chat template (see :func:`~gptdriver.planners.lm.templates.ensure_chat_template`).
    decoding: every decoding setting (:class:`~gptdriver.planners.lm.decoding.DecodingConfig`; None:
        the defaults), kept whole as ``self.decoding``; its ``dtype`` is the loader's, not this class's.
    converses: the model is a chat model that can answer a follow-up turn (an ``hf:`` model); models
        trained here to plan answer one turn only.
    """

    def __init__(
        self,
        model,
        tokenizer,
        decoding: DecodingConfig | None = None,
        *,
        name: str = "local",
        converses: bool = False,
    ):
        self.name = name
        self.converses = converses
        self.model = model
        self.tokenizer = tokenizer
        self.decoding = decoding = decoding or DecodingConfig()
        self.sampling = decoding.sampling()
        self.threads = decoding.threads
        if (
            self.threads is None
            and model.device.type == "cpu"
            and sum(p.numel() for p in model.parameters()) < SMALL_MODEL_PARAMETERS
        ):
            self.threads = 1
        self.stats = DecodeStats()  # accumulated over every call, for benchmarks
        self._grammar = None
        self._prefix_cache = PrefixCache()
        self._prefixes: dict[str, list[int]] = {}
        self._typical: list[list[int]] | None = None

    @property
    def _typical_answers(self) -> list[list[int]]:
        """Token ids of typical thoughts, which prompt lookup may copy from (see generation)."""
        if self._typical is None:
            self._typical = [text_ids(self.tokenizer, text) for text in typical_thoughts()]
        return self._typical

    @property
    def grammar(self):
        if self._grammar is None:
            from gptdriver.planners.lm.constrained import TrajectoryGrammar

            self._grammar = TrajectoryGrammar(self.tokenizer)
        return self._grammar

    @property
    def constrained(self) -> bool:
        return self.decoding.constrained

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
        threads = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                for start in range(0, len(runnable), self.decoding.batch_size):
                    batch = runnable[start : start + self.decoding.batch_size]
                    started = time.perf_counter()
                    budget = min(budgets[i] for i in batch)
                    answers = self._answers(
                        [encoded[i] for i in batch], [prompts[i].system for i in batch], reasoning, budget
                    )
                    latency = (time.perf_counter() - started) / len(batch)
                    for index, (text, generated, alternatives) in zip(batch, answers):
                        completions[index] = Completion(
                            text=text,
                            prompt_tokens=len(encoded[index]),
                            completion_tokens=generated,
                            latency_s=latency,
                            alternatives=alternatives,
                        )
        finally:
            self.model.train(was_training)
            torch.set_num_threads(threads)
        return completions

    def _budget(self, prompt_tokens: int) -> int:
        """The free-token budget a prompt of this length leaves (below 1: it does not fit)."""
        limit = self.max_positions()
        if limit is None:
            return self.decoding.max_new_tokens
        room = limit - prompt_tokens - (TRAJECTORY_ROOM if self.constrained else 0)
        return min(self.decoding.max_new_tokens, room)

    def _answers(
        self, batch: list[list[int]], systems: list[str], reasoning: bool, budget: int
    ) -> list[tuple[str, int, tuple[tuple[str, np.ndarray], ...]]]:
        """Per prompt of the batch, its answer's text, the tokens the decoder wrote for it and the
        other trajectories it wrote (labelled)."""
        weighing = (
            MetaActionWeighing() if self.decoding.weighs_meta_actions and reasoning and self.constrained else None
        )
        answers, stats = decode(
            self.model,
            self.tokenizer,
            batch,
            grammar=self.grammar if self.constrained else None,
            reasoning=reasoning,
            max_new_tokens=budget,
            prefix=self._shared_prefix(batch, systems),
            prefix_cache=self._prefix_cache,
            sampling=self.sampling,
            consistent_numbers=self.decoding.consistent_numbers,
            median_numbers=self.decoding.median_numbers,
            weighing=weighing,
            proposals=self._typical_answers if reasoning else (),
        )
        self.stats.add(stats)
        if weighing is None:
            per_prompt = self.sampling.samples if self.sampling else 1
            answers = [answers[i : i + per_prompt] for i in range(0, len(answers), per_prompt)]
        return [
            self._weighed(answer) if isinstance(answer, WeighedAnswer) else self._joined(answer) for answer in answers
        ]

    def _shared_prefix(self, batch: list[list[int]], systems: list[str]) -> list[int] | None:
        """The prompt prefix the whole batch shares (its system turn), if any: its KV cache is reused."""
        if len(set(systems)) != 1:
            return None
        candidate = self._prefixes.get(systems[0])
        if candidate is None:
            candidate = self._prefixes[systems[0]] = shared_prefix_ids(self.tokenizer, systems[0])
        # Every prompt must start with it and keep at least one token of its own.
        if candidate and all(len(ids) > len(candidate) and ids[: len(candidate)] == candidate for ids in batch):
            return candidate
        return None

    def _joined(self, samples: list[list[int]], label: str = "") -> tuple[str, int, tuple]:
        """One answer from its samples' token ids (the median trajectory of several), with the
        tokens written and, of several samples, each sample's trajectory (labelled after ``label``)."""
        texts = [self.tokenizer.decode(ids, skip_special_tokens=True) for ids in samples]
        if len(texts) == 1:
            return texts[0], _generated_tokens(samples), ()
        return median_answer(texts), _generated_tokens(samples), _parsed(texts, f"{label}sample ")

    def _weighed(self, answer: WeighedAnswer) -> tuple[str, int, tuple]:
        """The answer whose trajectory is the belief-weighted mean of its branches' trajectories
        (see :mod:`~gptdriver.planners.lm.meta_mixture`); its text names the most likely action.
        Each branch's trajectory (and samples) are the alternatives."""
        head = meta_mixture.answer_head(self.tokenizer.decode(answer.thoughts, skip_special_tokens=True))
        trajectories, written, alternatives = [], len(answer.thoughts), []
        for action, _, samples in answer.branches:
            text, generated, sampled = self._joined(samples, f"meta action {action}, ")
            trajectories.append(parse_output(text).trajectory)
            written += generated
            if trajectories[-1] is not None:
                alternatives.append((f"meta action {action}", trajectories[-1]))
            alternatives += sampled
        mixed = meta_mixture.mixed_trajectory(trajectories, [weight for _, weight, _ in answer.branches])
        action = answer.branches[0][0]
        text = meta_mixture.continued_answer(head, action) + "\n" + formatting.point_list(mixed)
        return text, written, tuple(alternatives)


def _parsed(texts: list[str], label: str) -> tuple[tuple[str, np.ndarray], ...]:
    """The trajectories of the texts that parse, labelled ``label`` and their number from 1."""
    parsed = ((f"{label}{number}", parse_output(text).trajectory) for number, text in enumerate(texts, start=1))
    return tuple((name, trajectory) for name, trajectory in parsed if trajectory is not None)


def _generated_tokens(samples: list[list[int]]) -> int:
    """Tokens the decoder wrote for one prompt: the shared reasoning once, then each sample's own."""
    first = samples[0]
    total = len(first)
    for other in samples[1:]:
        shared = next((i for i, (a, b) in enumerate(zip(first, other)) if a != b), min(len(first), len(other)))
        total += len(other) - shared
    return total
