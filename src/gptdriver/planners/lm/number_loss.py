"""A regression loss on the trajectory's number tokens (``train --number-loss``; not in the paper).

Cross entropy scores a number token as right or wrong: writing 8.97 for a true 8.98 costs as much
as writing 3.97. The shipped checkpoint showed what that teaches: its decimals did not depend on the
integer before them, and its error within a manoeuvre stayed above the ego MLP's, which is trained
on distances. This term adds the distance. At each target position of a trajectory number the
model's belief over the tokens that could stand there is read as a value, its expectation is
compared with the true value in metres, and the Huber loss of the difference (quadratic below
1 m, linear above, so a far-off belief does not swamp the cross entropy) is added to the train loss.
This is the regression-like number token loss of Zausinger et al. (2024), in metres and over whole
digit groups.

Which tokens can stand at a position, and what each one is worth:

* a token that is a whole integer ("23" of "23.17" with paper-style splitting): any integer token,
  worth its value in metres;
* a token of L digits inside a longer run (the "17" of "23.17", or each digit with one token per
  digit): any token of L digits, worth its value times its place (10^-2 m for "17").

Tokens are numbers when their text is all ASCII digits, so the rule fits the embedded tokenizer and
Hugging Face ones alike; a sign is not a digit and is left to the cross entropy.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.language.reasoning import TRAJECTORY_HEADER

WHOLE_INTEGER = 0  # the candidate class of a token that is a whole integer; class L (1-3): L-digit tokens
MAX_GROUP_DIGITS = 3  # the longest digit group a position is scored over
HUBER_METRES = 1.0  # where the loss turns from quadratic to linear


@dataclass(frozen=True)
class NumberVocabulary:
    """The tokenizer's digit tokens.

    values: (V,) each token's value as an integer read of its digits, 0 for other tokens.
    candidates: (MAX_GROUP_DIGITS + 1, V) which tokens may stand in each candidate class (row
        ``WHOLE_INTEGER``: integer tokens without leading zeros; row L: tokens of exactly L digits).
    """

    values: np.ndarray
    candidates: np.ndarray
    _on_device: dict = field(default_factory=dict, compare=False, repr=False)  # device -> (values, candidates)

    @classmethod
    def of(cls, tokenizer) -> NumberVocabulary:
        size = len(tokenizer)
        values = np.zeros(size, dtype=np.float64)
        candidates = np.zeros((MAX_GROUP_DIGITS + 1, size), dtype=bool)
        for token_id in range(size):
            text = tokenizer.decode([token_id])
            if not (text.isascii() and text.isdigit()) or len(text) > MAX_GROUP_DIGITS:
                continue
            values[token_id] = int(text)
            candidates[len(text), token_id] = True
            candidates[WHOLE_INTEGER, token_id] = text == "0" or not text.startswith("0")
        if not candidates.any():
            raise GptDriverError("--number-loss: the tokenizer has no digit tokens to score")
        return cls(values=values, candidates=candidates)

    def tensors(self, device):
        """``values`` (float32) and ``candidates`` as torch tensors on ``device``, made once per device:
        the loss runs every training step."""
        if device not in self._on_device:
            import torch

            self._on_device[device] = (
                torch.as_tensor(self.values, dtype=torch.float32, device=device),
                torch.as_tensor(self.candidates, device=device),
            )
        return self._on_device[device]


def number_targets(tokenizer, answer: str, vocabulary: NumberVocabulary) -> tuple[list[int], list[float]]:
    """Per token of ``answer`` (tokenized as :func:`~gptdriver.planners.lm.templates.answer_ids` does,
    without its end token): the candidate class of a trajectory digit token (-1 elsewhere), and the
    metres one unit of its value is worth (0 elsewhere)."""
    try:
        encoded = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    except NotImplementedError:
        raise GptDriverError("--number-loss needs a fast tokenizer (one that maps tokens to characters)") from None
    start = answer.find(TRAJECTORY_HEADER)
    if start < 0:
        raise GptDriverError(f"a target answer has no {TRAJECTORY_HEADER!r} line to score: {answer[:80]!r}")
    runs = [(m.start(), m.end()) for m in re.finditer(r"\d+", answer) if m.start() > start]
    classes, scales = [], []
    run_index = 0
    for token_id, (token_start, token_end) in zip(encoded["input_ids"], encoded["offset_mapping"]):
        while run_index < len(runs) and runs[run_index][1] <= token_start:
            run_index += 1
        within = run_index < len(runs) and runs[run_index][0] <= token_start and token_end <= runs[run_index][1]
        digits = token_end - token_start
        if not within or not 0 < digits <= MAX_GROUP_DIGITS:
            classes.append(-1)
            scales.append(0.0)
            continue
        run_start, run_end = runs[run_index]
        if answer[run_start - 1] == ".":  # a fraction: its place is set by where the token ends
            candidate_class, scale = digits, 10.0 ** -(token_end - run_start)
        else:
            whole = token_start == run_start and token_end == run_end
            candidate_class, scale = WHOLE_INTEGER if whole else digits, 10.0 ** (run_end - token_end)
        # A token whose characters are digits but whose text is not (a merged leading space) is left out.
        scored = bool(vocabulary.candidates[candidate_class, token_id])
        classes.append(candidate_class if scored else -1)
        scales.append(scale if scored else 0.0)
    return classes, scales


def number_token_loss(logits, labels, classes, scales, vocabulary: NumberVocabulary, num_items_in_batch=None):
    """The Huber loss, in metres, of each trajectory number token's expected value against the true
    one: (B, T, V) logits, (B, T) labels, classes (-1: not scored) and scales, each position
    predicting the next one's label. Summed and divided by the labelled tokens, as the causal-LM
    cross entropy divides, so the two add up."""
    import torch
    import torch.nn.functional as F

    logits, labels, classes, scales = logits[:, :-1], labels[:, 1:], classes[:, 1:], scales[:, 1:]
    values, candidates = vocabulary.tensors(logits.device)
    total = logits.new_zeros((), dtype=torch.float32)
    for candidate_class in range(candidates.shape[0]):
        where = classes == candidate_class
        if not where.any():
            continue
        beliefs = logits[where].float().masked_fill(~candidates[candidate_class], float("-inf")).softmax(-1)
        expected = beliefs @ values
        error = (expected - values[labels[where]]) * scales[where].float()
        total = total + F.huber_loss(error, torch.zeros_like(error), delta=HUBER_METRES, reduction="sum")
    count = num_items_in_batch if num_items_in_batch is not None else (labels != -100).sum()
    return total / count
