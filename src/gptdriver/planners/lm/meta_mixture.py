"""Weighing the meta actions: the trajectory as the mixture over the model's meta-action belief.

The answer's meta action is one greedy choice, and the trajectory then follows it. The model often
spreads its belief over two meta actions (keep the speed or accelerate; turn or go straight), and a
trajectory committed to one of them is far from the truth when the other happens. On the shipped
checkpoint's corpus the frames where the greedy meta action differs from the rule label carry most
of the error (docs/models.md has the numbers).

So the decoder (:mod:`~gptdriver.planners.lm.generation`, with a ``MetaActionWeighing``) writes
the greedy thoughts up to ``Meta Action:``, then scores every meta action the rules can write
(:func:`~gptdriver.language.meta_action.every_meta_action`) as their continuation in one forward
pass over the answer's own KV cache, the continuations laid out as a trie (:func:`action_tree`);
each likely action (:meth:`MetaActionBelief.likely`) forks the answer's cache into a trajectory
after it, and the answer is their mean weighted by the belief (:func:`mixed_trajectory`). Distance
rewards the middle of a belief, as with median numbers (see docs/results.md for what it measured).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gptdriver.language.meta_action import every_meta_action
from gptdriver.language.reasoning import META_ACTION_PREFIX, TRAJECTORY_HEADER

META_LINE = META_ACTION_PREFIX.rstrip()  # "Meta Action:"; the space may belong to the next token
# Meta actions below this share of the belief are left out (and the rest renormalised): each kept
# one costs a trajectory's decoding. Lower thresholds and more actions scored no better (docs/models.md).
MIN_WEIGHT = 0.05
MAX_ACTIONS = 4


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


@dataclass(frozen=True)
class ActionTree:
    """Every meta action's continuation of one answer, as a trie of token ids: the decoder scores
    all of them in one forward pass over the answer's KV cache, each shared prefix computed once
    (the 31 continuations hold about 280 tokens; their trie about 80).

    sequences: per action, the whole sequence it scores: prompt, thoughts, ``Meta Action:``, the
        action, ``Trajectory:`` (tokenized as training tokenizes the answer).
    start: how many leading tokens all sequences share; the trie holds the rest.
    tokens, parents, depths: (N,) the trie's nodes breadth first: token id, parent node (-1: the
        node follows the shared part) and depth (0: the first token after the shared part).
    paths: (A, N) 1 where a node lies on an action's continuation.
    """

    actions: tuple[str, ...]
    sequences: tuple[tuple[int, ...], ...]
    start: int
    tokens: np.ndarray
    parents: np.ndarray
    depths: np.ndarray
    paths: np.ndarray

    def belief(self, last_shared, nodes) -> MetaActionBelief:
        """The belief from log-probabilities: ``last_shared`` (V,) after the shared part's last
        token, ``nodes`` (N, V) after each node."""
        after = np.concatenate([np.asarray(last_shared)[None], np.asarray(nodes)])  # row 0: the shared part
        scores = self.paths @ after[self.parents + 1, self.tokens]
        probabilities = np.exp(scores - scores.max())
        return MetaActionBelief(self.actions, probabilities / probabilities.sum())


def action_tree(tokenizer, prompt: Sequence[int], head: str) -> ActionTree:
    """The trie of every meta action's continuation of an answer whose thoughts are ``head``,
    after the prompt's token ids ``prompt``."""
    from gptdriver.planners.lm.templates import text_ids

    actions = tuple(action.text for action in every_meta_action())
    sequences = tuple(tuple(prompt) + tuple(text_ids(tokenizer, continued_answer(head, action))) for action in actions)
    start = _common_length(sequences)
    children: dict[tuple[int, int], int] = {}  # (parent node, token) -> node
    tokens, parents, depths = [], [], []
    paths = np.zeros((len(actions), sum(len(s) - start for s in sequences)), dtype=np.float64)
    # Breadth first: depth by depth over every sequence, so a node's parent comes before it.
    ends = [-1] * len(sequences)
    for depth in range(max(len(s) for s in sequences) - start):
        for a, sequence in enumerate(sequences):
            if start + depth >= len(sequence):
                continue
            key = (ends[a], sequence[start + depth])
            if key not in children:
                children[key] = len(tokens)
                tokens.append(key[1])
                parents.append(key[0])
                depths.append(depth)
            ends[a] = children[key]
            paths[a, ends[a]] = 1.0
    return ActionTree(
        actions=actions,
        sequences=sequences,
        start=start,
        tokens=np.array(tokens, dtype=np.int64),
        parents=np.array(parents, dtype=np.int64),
        depths=np.array(depths, dtype=np.int64),
        paths=paths[:, : len(tokens)],
    )


def mixed_trajectory(trajectories: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """(6, 2) mean of K (6, 2) trajectories (same frame and units) with weights summing to one."""
    stacked = np.stack([np.asarray(t, dtype=np.float64) for t in trajectories])
    return np.tensordot(np.asarray(weights, dtype=np.float64), stacked, axes=1)


def _common_length(sequences: Sequence[Sequence[int]]) -> int:
    """Length of the prefix all sequences share (each keeps at least one token of its own)."""
    first, length = sequences[0], min(map(len, sequences)) - 1
    for other in sequences[1:]:
        length = min(length, next((i for i, (a, b) in enumerate(zip(first, other)) if a != b), length))
    return length
