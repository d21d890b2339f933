"""Weighing the meta actions: the trajectory as the mixture over the model's meta-action belief.

The answer's meta action is one greedy choice, and the trajectory then follows it. The model often
spreads its belief over two meta actions (keep the speed or accelerate; turn or go straight), and a
trajectory committed to one of them is far from the truth when the other happens. On the corpus of
the shipped checkpoint the greedy meta action differed from the rule label on a third of the val
frames, and those frames carried two thirds of the error; with the label's reasoning forced in
(an oracle), the same model scored 0.96 m against 1.27 m.

So, after the greedy thoughts, :func:`meta_action_beliefs` scores every meta action the rules can
write (:func:`~gptdriver.language.meta_action.every_meta_action`) as the continuation of
``Meta Action:``; the decoder writes a trajectory after each likely one (:meth:`MetaActionBelief.likely`);
and the answer is their mean weighted by the belief (:func:`mixed_trajectory`). Distance rewards
the middle of a belief, as with median numbers. Across meta actions the weighted mean scored
1.12 m on 256 val frames where the weighted coordinate median scored 1.17 and greedy 1.22.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gptdriver.language.meta_action import every_meta_action
from gptdriver.language.reasoning import META_ACTION_PREFIX, TRAJECTORY_HEADER

META_LINE = META_ACTION_PREFIX.rstrip()  # "Meta Action:"; the space may belong to the next token
# Meta actions below this share of the belief are left out (and the rest renormalised): each kept
# one costs a trajectory's decoding. 1 % and up to 8 actions scored as 5 % and 4 (1.12 m, 256 frames).
MIN_WEIGHT = 0.05
MAX_ACTIONS = 4
# Scoring copies each prompt's KV cache once per meta action; prompts are scored in groups of at
# most this many cached positions (about 0.5 GB for the embedded model), so memory stays bounded.
SCORED_POSITIONS = 1 << 16


@dataclass(frozen=True)
class MetaActionBelief:
    """The model's probability for each meta action, after one answer's thoughts.

    actions: meta-action texts, every one the rules can write; probabilities: (len(actions),),
    summing to one.
    """

    actions: tuple[str, ...]
    probabilities: np.ndarray

    def likely(self, min_weight: float = MIN_WEIGHT, max_actions: int = MAX_ACTIONS) -> list[tuple[str, float]]:
        """The most likely actions, best first: at most ``max_actions`` of those with at least
        ``min_weight`` (always the best one), with their probabilities renormalised over them."""
        order = np.argsort(-self.probabilities, kind="stable")[:max_actions]
        kept = [i for i in order if self.probabilities[i] >= min_weight] or [int(order[0])]
        total = float(self.probabilities[kept].sum())
        return [(self.actions[i], float(self.probabilities[i]) / total) for i in kept]


def answer_head(text: str) -> str | None:
    """An answer's thoughts: its text before ``Meta Action:``; None when it has no meta action."""
    head, found, _ = text.partition(META_LINE)
    return head if found else None


def continued_answer(head: str, action: str) -> str:
    """The answer text up to the trajectory: the thoughts, ``action`` as the meta action, the header."""
    return f"{head}{META_ACTION_PREFIX}{action}\n{TRAJECTORY_HEADER}"


def meta_action_beliefs(
    model, tokenizer, prompts: list[list[int]], heads: list[str], prefix: Sequence[int] = (), prefix_cache=None
) -> list[MetaActionBelief]:
    """Per prompt (token ids up to the answer) and its answer's thoughts ``head``, the belief over
    every meta action as their continuation, scored through the ``Trajectory:`` header (so each
    action's end counts too). Two forward passes for the batch: the part each prompt's 31
    continuations share, left-padded, then the continuations together from copies of its cache.

    prefix: token ids every prompt starts with, whose cache ``prefix_cache`` holds.
    """
    from gptdriver.planners.lm.templates import text_ids

    actions = tuple(action.text for action in every_meta_action())
    per_prompt = [[prompt + text_ids(tokenizer, continued_answer(head, action)) for action in actions] for prompt, head in zip(prompts, heads)]
    longest = max((len(sequence) for sequences in per_prompt for sequence in sequences), default=1)
    group = max(1, SCORED_POSITIONS // (len(actions) * longest))
    beliefs = []
    for start in range(0, len(per_prompt), group):
        scores = _continuation_scores(model, tokenizer, per_prompt[start : start + group], prefix, prefix_cache)
        for row in scores:
            probabilities = np.exp(row - row.max())
            beliefs.append(MetaActionBelief(actions, probabilities / probabilities.sum()))
    return beliefs


def _continuation_scores(model, tokenizer, per_prompt: list[list[list[int]]], prefix, prefix_cache) -> np.ndarray:
    """(prompts, continuations) log-probabilities of each prompt's token sequences after the part
    they share."""
    import torch

    from gptdriver.planners.lm.generation import new_cache

    count = len(per_prompt[0])  # continuations per prompt
    shared = [_common_length(sequences) for sequences in per_prompt]
    start = len(prefix) if prefix and prefix_cache is not None and min(shared) > len(prefix) else 0
    rows, device = len(per_prompt), model.device
    cache = prefix_cache.get(model, list(prefix), rows) if start else new_cache(model)
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
    # The shared parts, left-padded so each row's last real token is in the last column.
    width = max(shared) - start
    ids = torch.full((rows, width), pad, dtype=torch.long)
    mask = torch.zeros((rows, start + width), dtype=torch.long)
    mask[:, :start] = 1
    positions = torch.zeros((rows, width), dtype=torch.long)
    for row, (sequences, length) in enumerate(zip(per_prompt, shared)):
        n = length - start
        ids[row, width - n :] = torch.tensor(sequences[0][start:length])
        mask[row, start + width - n :] = 1
        positions[row, width - n :] = torch.arange(start, length)
    with torch.inference_mode():
        first = model(
            input_ids=ids.to(device), attention_mask=mask.to(device), position_ids=positions.to(device),
            cache=cache, use_cache=True, logits_to_keep=1,
        ).logits[:, -1].float().log_softmax(-1).cpu()
        # Then every continuation, right-padded after its prompt's cache rows.
        tails = [sequence[length:] for sequences, length in zip(per_prompt, shared) for sequence in sequences]
        tail_width = max(map(len, tails))
        tail_ids = torch.full((len(tails), tail_width), pad, dtype=torch.long)
        tail_mask = torch.zeros((len(tails), tail_width), dtype=torch.long)
        tail_positions = torch.zeros((len(tails), tail_width), dtype=torch.long)
        for row, tail in enumerate(tails):
            tail_ids[row, : len(tail)] = torch.tensor(tail)
            tail_mask[row, : len(tail)] = 1
            length = shared[row // count]
            tail_positions[row] = torch.arange(length, length + tail_width)
        cache.batch_repeat_interleave(count)
        logits = model(
            input_ids=tail_ids.to(device),
            attention_mask=torch.cat([mask.repeat_interleave(count, dim=0), tail_mask], dim=1).to(device),
            position_ids=tail_positions.to(device),
            cache=cache,
            use_cache=True,
        ).logits.float().log_softmax(-1).cpu()
    scores = np.empty((rows, count))
    for row, tail in enumerate(tails):
        picked = logits[row, torch.arange(len(tail) - 1), torch.tensor(tail[1:], dtype=torch.long)]
        scores[row // count, row % count] = float(first[row // count, tail[0]]) + float(picked.sum())
    return scores


def mixed_trajectory(trajectories: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """(6, 2) mean of K (6, 2) trajectories (same frame and units) with weights summing to one."""
    stacked = np.stack([np.asarray(t, dtype=np.float64) for t in trajectories])
    return np.tensordot(np.asarray(weights, dtype=np.float64), stacked, axes=1)


def _common_length(sequences: list[list[int]]) -> int:
    """Length of the prefix all sequences share (each keeps at least one token of its own)."""
    first, length = sequences[0], min(map(len, sequences)) - 1
    for other in sequences[1:]:
        length = min(length, next((i for i, (a, b) in enumerate(zip(first, other)) if a != b), length))
    return length
