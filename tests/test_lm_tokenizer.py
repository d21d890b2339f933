"""The embedded tokenizer: number splitting, chat template, save/load as a normal HF tokenizer."""

from __future__ import annotations

import pytest

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import ChatPrompt
from gptdriver.planners.lm.templates import (
    PLAIN_CHAT_TEMPLATE,
    answer_ids,
    ensure_chat_template,
    prompt_ids,
    shared_prefix_ids,
)
from gptdriver.planners.lm.tokenizer import END_TOKEN, TokenizerConfig, train_tokenizer
from lm_support import TINY_WORD_VOCAB, corpus, varied_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores


@pytest.fixture(scope="module")
def texts():
    return corpus(varied_frames(12))


@pytest.fixture(scope="module")
def paper(texts):
    return train_tokenizer(texts, TokenizerConfig(number_split="paper", word_vocab_size=TINY_WORD_VOCAB))


@pytest.fixture(scope="module")
def digits(texts):
    return train_tokenizer(texts, TokenizerConfig(number_split="digits", word_vocab_size=TINY_WORD_VOCAB))


def pieces(tokenizer, text):
    return tokenizer.convert_ids_to_tokens(tokenizer(text, add_special_tokens=False)["input_ids"])


def test_paper_split_cuts_metres_and_centimetres(paper):
    assert pieces(paper, "23.17") == ["23", ".", "17"]
    assert pieces(paper, "-0.05") == ["-", "0", ".", "05"]
    # Groups of up to three digits, as GPT-3.5's tokenizer; any group is one token, seen or not.
    assert pieces(paper, "987.65") == ["987", ".", "65"]
    assert pieces(paper, "1234") == ["123", "4"]


def test_digit_split_gives_one_token_per_digit(digits):
    assert pieces(digits, "23.17") == ["2", "3", ".", "1", "7"]
    assert all(sum(c.isdigit() for c in token) <= 1 for token in digits.get_vocab())


def test_format_pieces_tokenize_the_same_in_any_context(paper):
    alone = pieces(paper, "), (")
    assert len(alone) == 1  # the point separator is one token
    in_list = pieces(paper, "[(1.00,2.00), (3.00,4.00)]")
    assert in_list == [
        "[",
        "(",
        "1",
        ".",
        "00",
        ",",
        "2",
        ".",
        "00",
        *alone,
        "3",
        ".",
        "00",
        ",",
        "4",
        ".",
        "00",
        ")",
        "]",
    ]


def test_words_merge_and_text_round_trips(texts):
    tokenizer = train_tokenizer(texts)  # the default vocabulary size
    sample = texts[2]  # an assistant message with reasoning
    ids = tokenizer(sample, add_special_tokens=False)["input_ids"]
    assert tokenizer.decode(ids) == sample
    # Frequent words (with their leading space) became single tokens.
    assert len(pieces(tokenizer, "Trajectory")) == 1 and len(pieces(tokenizer, " Notable Objects")) == 2


def test_chat_template_prompt_and_answer(paper):
    prompt = ChatPrompt(system="sys", user="hello 1.5")
    ids = prompt_ids(paper, prompt)
    text = paper.decode(ids)
    assert text == "<|system|>sys<|end|><|user|>hello 1.5<|end|><|assistant|>"
    answer = answer_ids(paper, "Trajectory:")
    assert answer[-1] == paper.eos_token_id and paper.convert_ids_to_tokens(answer[-1]) == END_TOKEN
    prefix = shared_prefix_ids(paper, "sys")
    assert ids[: len(prefix)] == prefix and paper.decode(prefix) == "<|system|>sys<|end|><|user|>"


def test_saved_tokenizer_loads_with_auto_tokenizer(paper, tmp_path):
    from transformers import AutoTokenizer

    paper.save_pretrained(tmp_path)
    loaded = AutoTokenizer.from_pretrained(tmp_path)
    prompt = ChatPrompt(system="s", user="u 12.34")
    assert prompt_ids(loaded, prompt) == prompt_ids(paper, prompt)
    assert pieces(loaded, "456.78") == ["456", ".", "78"]
    assert loaded.pad_token_id is not None and loaded.eos_token_id == paper.eos_token_id


def test_tokenizer_without_chat_template_gets_the_plain_one(paper, tmp_path):
    from transformers import AutoTokenizer

    paper.save_pretrained(tmp_path)
    (tmp_path / "chat_template.jinja").unlink()
    bare = AutoTokenizer.from_pretrained(tmp_path)
    assert not bare.chat_template
    with pytest.warns(UserWarning, match="no chat template"):
        assert ensure_chat_template(bare, "tiny") is True
    assert bare.chat_template == PLAIN_CHAT_TEMPLATE
    assert bare.decode(prompt_ids(bare, ChatPrompt(system="s", user="u"))) == "System: s\n\nUser: u\n\nAssistant: "


def test_bad_tokenizer_settings_are_user_errors():
    with pytest.raises(GptDriverError, match="number split"):
        TokenizerConfig(number_split="words")
    with pytest.raises(GptDriverError, match="at least 300"):
        TokenizerConfig(word_vocab_size=10)
