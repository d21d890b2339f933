"""Constrained decoding of the trajectory: a token-level automaton for ``[(x1,y1), ..., (x6,y6)]``.

The trajectory is written exactly as :mod:`gptdriver.language.formatting` writes targets: fixed
pieces (``[(``, ``,``, ``), (``, ``)]``) around 12 numbers with two decimals. The automaton walks
that format one token at a time:

* a fixed piece is tokenized once; its tokens are **forced**: the decoder appends them without a
  model call of its own (they are fed together with the next chosen token);
* a number is a path in a trie of the tokenizations of every number from -99.99 to 99.99 (the
  parser rejects beyond 100 m). Trie nodes with one child are forced too, so with the ``paper``
  tokenizer ("23" "." "17") the model chooses only the sign-or-integer and the decimals, and with
  one token per digit it also chooses where the integer part ends.

At a choice, :meth:`TrajectoryGrammar.allowed` gives the token ids the format permits; the decoder
takes the best of them, so whatever the model's weights, the text parses.

**Consistent numbers.** The model chooses a number's integer part before its decimals, and the
embedded model's decimals barely depend on the integer it chose: they are a mixture over the
integers it considered. Near an integer boundary this writes numbers the model never meant: torn
between "8" and "9" for a true 8.98, it may choose "9" and then write "97", 9.97, a metre off, and
the rest of the trajectory follows that first step (a measured case: docs/models.md).
:meth:`TrajectoryGrammar.split_window` reads such a split: when an adjacent alternative keeps real
probability, the value the model believes in lies near the boundary between the two, so the rest
of the number is kept to the half of the chosen bucket that touches it (9.00 to 9.49 here).

**Median numbers.** Greedy decoding takes the most likely token at each choice, the mode of the
model's belief. The planner is scored on distance, and what minimises the expected distance to a
belief is its median, not its mode. The buckets of a choice have a value order ("-" below "0"
below "1" ... below "99"; "00" below "01" ... for the decimals), so
:meth:`TrajectoryGrammar.median_choice` takes the bucket where their cumulative probability
reaches one half: with 40 % on "8", 30 % on "9" and 30 % on "12", it
writes 9, not 8. What it gains on the shipped checkpoint is in docs/models.md.

The pieces are tokenized one by one. With the embedded tokenizer, which never merges across them,
that is exactly how the training text is tokenized; with another tokenizer the text is still the
valid format, in possibly unusual tokens.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import FUTURE_STEPS
from gptdriver.language import formatting
from gptdriver.language.reasoning import TRAJECTORY_HEADER

MAX_INTEGER = 99  # |coordinate| < 100 m: the parser's limit
# A split between adjacent buckets (see split_window): the neighbour keeps at least this share of
# the probability, and several times what the bucket's other neighbour keeps, so the belief leans
# one way rather than being merely wide.
MIN_SPLIT_PROBABILITY = 0.1
ONE_SIDED_RATIO = 3.0


@dataclass(frozen=True)
class GrammarState:
    """Where the decoder is: ``slot`` indexes the pieces and numbers in order; ``node`` is the
    position in a fixed piece's tokens or the trie node of a number."""

    slot: int
    node: int


class TrajectoryGrammar:
    """The token automaton of one tokenizer (build once per tokenizer; it is reused)."""

    def __init__(self, tokenizer, steps: int = FUTURE_STEPS):
        self._tokenizer = tokenizer
        probe = formatting.point_list(np.zeros((steps, 2)))
        pieces = re.split(r"-?\d+\.\d+", probe)  # 2 * steps numbers between 2 * steps + 1 pieces
        self._fixed = [self.tokenize(piece) for piece in pieces]
        self._n_slots = len(pieces) + 2 * steps
        self._children: list[dict[int, int]] = [{}]
        self._leaf: list[bool] = [False]
        self._span: list[list[float]] = [[np.inf, -np.inf]]  # per node: the least and greatest number below it
        self._build_number_trie()
        self._allowed: dict = {}  # trie node -> (K,) tensor of its children's token ids
        self._child_spans: dict = {}  # trie node -> (K,) lows and highs of its children, as allowed() orders them
        self._orders: dict = {}  # trie node -> _value_order() of all its children
        self.header_ids = self.tokenize(TRAJECTORY_HEADER + "\n")  # written after the reasoning
        self.newline_ids = self.tokenize("\n")
        self._check_round_trip(steps)

    def tokenize(self, text: str) -> list[int]:
        return list(self._tokenizer(text, add_special_tokens=False)["input_ids"])

    def _build_number_trie(self) -> None:
        numbers = [
            f"{sign}{integer}.{fraction:0{formatting.DECIMALS}d}"
            for sign in ("", "-")
            for integer in range(MAX_INTEGER + 1)
            for fraction in range(10**formatting.DECIMALS)
        ]
        for text, ids in zip(numbers, self._tokenizer(numbers, add_special_tokens=False)["input_ids"]):
            value = float(text)
            node = 0
            for token in ids:
                child = self._children[node].get(token)
                if child is None:
                    child = len(self._children)
                    self._children[node][token] = child
                    self._children.append({})
                    self._leaf.append(False)
                    self._span.append([np.inf, -np.inf])
                node = child
                span = self._span[node]
                span[0], span[1] = min(span[0], value), max(span[1], value)
            self._leaf[node] = True
        if any(leaf and children for leaf, children in zip(self._leaf, self._children)):
            raise GptDriverError("the tokenizer writes one number as the start of another; cannot constrain decoding")

    def _check_round_trip(self, steps: int) -> None:
        """The pieces' tokens, decoded together, must spell the format: some tokenizers add a space
        to text tokenized alone (constrained decoding cannot be used with them)."""
        values = np.tile([[-12.34, 56.78]], (steps, 1)).ravel()
        ids = list(self._fixed[0])
        for index, value in enumerate(values):
            ids += self.tokenize(formatting.number(value)) + self._fixed[index + 1]
        expected = formatting.point_list(values.reshape(steps, 2))
        text = self._tokenizer.decode(ids)
        if text != expected:
            raise GptDriverError(
                f"this tokenizer cannot spell the trajectory format piece by piece (got {text[:60]!r}, "
                f"expected {expected[:60]!r}); plan with --no-constrained"
            )

    # -- walking the automaton ---------------------------------------------------------------

    def start(self) -> GrammarState:
        return GrammarState(0, 0)

    def done(self, state: GrammarState) -> bool:
        return state.slot >= self._n_slots

    def _is_number(self, slot: int) -> bool:
        return slot % 2 == 1

    def is_choice(self, state: GrammarState) -> bool:
        return not self.done(state) and self._is_number(state.slot) and len(self._children[state.node]) > 1

    def forced(self, state: GrammarState) -> tuple[list[int], GrammarState]:
        """The tokens the format fixes from ``state`` up to the next choice (or the end)."""
        tokens: list[int] = []
        slot, node = state.slot, state.node
        while slot < self._n_slots:
            if not self._is_number(slot):
                tokens += self._fixed[slot // 2][node:]
                slot, node = slot + 1, 0
            elif self._leaf[node]:
                slot, node = slot + 1, 0
            elif len(self._children[node]) == 1:
                ((token, node),) = self._children[node].items()
                tokens.append(token)
            else:
                break
        return tokens, GrammarState(slot, node)

    def allowed(self, state: GrammarState, window: tuple[float, float] | None = None):
        """(K,) int64 tensor of the token ids the format permits at a choice; with ``window``
        (from :meth:`split_window`), only those that can still end inside it (all, if none can)."""
        import torch

        ids = self._allowed.get(state.node)
        if ids is None:
            ids = torch.tensor(sorted(self._children[state.node]), dtype=torch.long)
            self._allowed[state.node] = ids
        if window is None:
            return ids
        lows, highs = self._spans(state.node)
        inside = (lows <= window[1]) & (highs >= window[0])
        return ids[torch.from_numpy(inside)] if inside.any() else ids

    def _spans(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        spans = self._child_spans.get(node)
        if spans is None:
            children = self._children[node]
            spans = np.array([self._span[children[token]] for token in sorted(children)]).T
            self._child_spans[node] = spans
        return spans[0], spans[1]

    def median_choice(self, state: GrammarState, allowed, probabilities) -> int | None:
        """The index into ``allowed`` of the bucket holding the median of the model's belief: the
        first, in value order, where the cumulative probability reaches one half. None where the
        buckets overlap (a digit tokenizer's "1" starts 1.xx and 1x.xx), so have no order."""
        ordered = self._value_order(state, allowed)
        if ordered is None:
            return None
        order, _, _ = ordered
        cumulative = np.cumsum(np.asarray(probabilities, dtype=np.float64)[order])
        return int(order[min(np.searchsorted(cumulative, 0.5 * cumulative[-1]), len(order) - 1)])

    def _value_order(self, state: GrammarState, allowed) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The buckets ``allowed`` (a subset of :meth:`allowed`, same order) in value order: the
        indices into ``allowed`` that sort them, and their lows and highs in that order. None where
        buckets overlap, so have no order."""
        every = self.allowed(state)
        whole = allowed is every  # no window: the node's own tensor, whose order is kept
        if whole and state.node in self._orders:
            return self._orders[state.node]
        lows, highs = self._spans(state.node)
        keep = np.isin(every.numpy(), allowed.numpy())
        order = np.argsort(lows[keep], kind="stable")
        lows, highs = lows[keep][order], highs[keep][order]
        ordered = None if np.any(highs[:-1] > lows[1:]) else (order, lows, highs)
        if whole:
            self._orders[state.node] = ordered
        return ordered

    def split_window(self, state: GrammarState, allowed, probabilities, token: int) -> tuple[float, float] | None:
        """The values the rest of this number must keep to, after ``token`` was chosen at ``state``
        from ``allowed`` with the model's ``probabilities`` (aligned with ``allowed``); None when
        the choice was not a one-sided split between adjacent buckets.

        Buckets are the value ranges below each choice ("9": 9.00 to 9.99, "-": every negative
        number). Where they overlap (a digit tokenizer's "1" starts 1.xx and 1x.xx), or do not
        touch (after that "1", "." leads to 1.xx and "0" to 10.xx), there is no boundary and no
        window. The window is centred on the boundary between the chosen bucket and its
        neighbour, as wide as the narrower of the two: "9" against "8" gives [8.495, 9.495], "0"
        against "-" gives [-0.5, 0.5].
        """
        ordered = self._value_order(state, allowed)
        if ordered is None:
            return None
        order, lows, highs = ordered
        probabilities = np.asarray(probabilities, dtype=np.float64)[order]
        chosen = int(np.flatnonzero(allowed.numpy()[order] == token)[0])
        sides = [k for k in (chosen - 1, chosen + 1) if 0 <= k < len(order)]
        if not sides:
            return None
        neighbour = max(sides, key=lambda k: probabilities[k])
        other = max((probabilities[k] for k in sides if k != neighbour), default=0.0)
        lean = probabilities[neighbour]
        if lean < MIN_SPLIT_PROBABILITY or lean < ONE_SIDED_RATIO * other:
            return None
        lower, upper = sorted((chosen, neighbour))
        step = 10.0**-formatting.DECIMALS
        if lows[upper] - highs[lower] > 1.5 * step:  # next in order, but not touching: "1." and "10"
            return None
        boundary = (highs[lower] + lows[upper]) / 2
        half = min(highs[k] - lows[k] + step for k in (chosen, neighbour)) / 2
        return boundary - half, boundary + half

    def advance(self, state: GrammarState, token: int) -> GrammarState:
        """The state after choosing ``token`` (one of :meth:`allowed`); KeyError otherwise."""
        return GrammarState(state.slot, self._children[state.node][token])
