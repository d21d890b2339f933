"""The regression loss on the trajectory's number tokens: which tokens it scores, at what place,
and that it grades a wrong number by its distance, which cross entropy does not."""

from __future__ import annotations

import re

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.language.reasoning import TRAJECTORY_HEADER
from gptdriver.planners.lm.number_loss import WHOLE_INTEGER, NumberVocabulary, number_targets, number_token_loss
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from gptdriver.planners.lm.training import IGNORE_INDEX, collate, tokenize_example
from lm_support import TINY_WORD_VOCAB, corpus, varied_frames


@pytest.fixture(scope="module", params=["paper", "digits"])
def setup(request):
    frames = varied_frames(3)
    tokenizer = train_tokenizer(
        corpus(frames), TokenizerConfig(number_split=request.param, word_vocab_size=TINY_WORD_VOCAB)
    )
    answer = build_chat(frames[0], PromptEncoder(PromptConfig(system_variant="short"))).assistant
    return request.param, tokenizer, answer


def _numbers_read_back(tokenizer, answer, classes, scales, vocabulary):
    """The numbers the scored tokens spell, each token's value times its place, summed per number."""
    ids = tokenizer(answer, add_special_tokens=False)["input_ids"]
    numbers, current = [], None
    for token_id, candidate_class, scale in zip(ids, classes, scales):
        if candidate_class >= 0:
            current = (current or 0.0) + vocabulary.values[token_id] * scale
        elif current is not None and tokenizer.decode([token_id]) != ".":  # the point stays inside a number
            numbers.append(round(current, 6))
            current = None
    return numbers + ([round(current, 6)] if current is not None else [])


def test_the_scored_tokens_spell_the_trajectory_numbers_at_their_place(setup):
    split, tokenizer, answer = setup
    vocabulary = NumberVocabulary.of(tokenizer)
    classes, scales = number_targets(tokenizer, answer, vocabulary)
    ids = tokenizer(answer, add_special_tokens=False)["input_ids"]
    assert len(classes) == len(scales) == len(ids)

    trajectory = answer[answer.index(TRAJECTORY_HEADER) :]
    truth = [abs(float(n)) for n in re.findall(r"-?\d+\.\d+", trajectory)]
    assert len(truth) == 12  # six waypoints, x and y
    assert _numbers_read_back(tokenizer, answer, classes, scales, vocabulary) == pytest.approx(truth)
    # The reasoning's numbers (and the sign, the point and the brackets) are left to cross entropy.
    header_token = next(i for i in range(len(ids)) if TRAJECTORY_HEADER in tokenizer.decode(ids[: i + 1]))
    assert all(c == -1 for c in classes[:header_token])
    scored = [(tokenizer.decode([t]), c, s) for t, c, s in zip(ids, classes, scales) if c >= 0]
    if split == "paper":  # "23.17": the integer whole, the centimetres as a two-digit group
        assert {c for _, c, _ in scored} == {WHOLE_INTEGER, 2}
        assert all((s == 1.0) if c == WHOLE_INTEGER else (s == 0.01 and len(text) == 2) for text, c, s in scored)
    else:  # one token per digit, each at its own place
        assert all(len(text) == 1 for text, _, _ in scored)
        assert {s for _, _, s in scored} >= {1.0, 0.1, 0.01}


def test_the_features_carry_the_targets_over_the_answer_and_padding_is_not_scored(setup):
    _, tokenizer, answer = setup
    vocabulary = NumberVocabulary.of(tokenizer)
    frames = varied_frames(3)
    examples = [build_chat(f, PromptEncoder(PromptConfig(system_variant="short"))) for f in frames[:2]]
    features = [tokenize_example(tokenizer, e, numbers=vocabulary) for e in examples]
    assert tokenize_example(tokenizer, examples[0]).number_classes is None  # no number loss: as before
    for f in features:
        assert len(f.number_classes) == len(f.number_scales) == len(f.input_ids)
        scored = np.array(f.number_classes) >= 0
        assert not (np.array(f.labels)[scored] == IGNORE_INDEX).any()  # answer tokens only
        assert f.number_classes[-1] == -1  # the end token
    batch = collate(tokenizer.pad_token_id)([vars(f) for f in features])
    padding = batch["attention_mask"] == 0
    assert padding.any()
    assert (batch["number_classes"][padding] == -1).all() and (batch["number_scales"][padding] == 0).all()


def _one_position_loss(tokenizer, vocabulary, belief: dict[str, float], truth: str, candidate_class: int, scale: float):
    """The loss at one scored position whose model belief over tokens is ``belief``."""
    import torch

    logits = torch.full((1, 2, len(tokenizer)), -30.0)
    for text, p in belief.items():
        logits[0, 0, tokenizer.convert_tokens_to_ids(text)] = float(np.log(p))
    labels = torch.tensor([[IGNORE_INDEX, tokenizer.convert_tokens_to_ids(truth)]])
    classes = torch.tensor([[-1, candidate_class]])
    scales = torch.tensor([[0.0, scale]])
    return number_token_loss(logits, labels, classes, scales, vocabulary).item()


def test_the_loss_grades_a_wrong_number_by_its_distance():
    frames = varied_frames(3)
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))
    vocabulary = NumberVocabulary.of(tokenizer)

    def loss(belief, truth="9", c=WHOLE_INTEGER, s=1.0):
        return _one_position_loss(tokenizer, vocabulary, belief, truth, c, s)

    assert loss({"9": 1.0}) == pytest.approx(0.0, abs=1e-6)
    # Cross entropy would score these alike (no mass on the truth); by distance, 8 is better than 3.
    assert loss({"8": 1.0}) == pytest.approx(0.5)  # Huber, quadratic below a metre: 1 ** 2 / 2
    assert loss({"3": 1.0}) == pytest.approx(6 - 0.5)  # linear above: |6| - 1/2
    assert loss({"8": 0.5, "9": 0.5}) == pytest.approx(0.5**2 / 2)  # the expectation, 8.5
    # Tokens outside the class do not count: a decimal position reads two-digit groups alone.
    assert loss({"50": 0.5, "5": 0.5}, truth="50", c=2, s=0.01) == pytest.approx(0.0, abs=1e-6)
    assert loss({"90": 1.0}, truth="50", c=2, s=0.01) == pytest.approx(0.4**2 / 2)


def test_a_tokenizer_without_digit_tokens_is_a_user_error():
    class Letters:
        def __len__(self):
            return 3

        def decode(self, ids):
            return "abc"[ids[0]]

    with pytest.raises(GptDriverError, match="no digit tokens"):
        NumberVocabulary.of(Letters())
