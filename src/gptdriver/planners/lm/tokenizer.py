"""The embedded model's tokenizer: byte-level BPE trained on the driving-language corpus.

Numbers are cut one of two ways (``number_split``):

* ``paper``: as GPT-3.5's tokenizer does and the paper describes, runs of digits in groups of up to
  three, so "23.17" is "23" "." "17" (metres, then centimetres). Every 1-3 digit group is a token
  of its own, whether or not the corpus holds it, so any coordinate can be written.
* ``digits``: one token per digit, "23.17" is "2" "3" "." "1" "7".

The pre-tokenizer also isolates the characters of the trajectory format (``[ ] ( ) , . -``) and the
point separator ``), (``, so a coordinate is tokenized the same whatever surrounds it: the
constrained decoder (:mod:`gptdriver.planners.lm.constrained`) tokenizes the format's pieces one
at a time and gets exactly the training tokens. Words merge as in GPT-2 (a leading space joins the
word).

The result is a ``transformers`` fast tokenizer with a chat template, saved and loaded like any
other (``save_pretrained`` / ``AutoTokenizer.from_pretrained``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Literal

from gptdriver.errors import GptDriverError

NumberSplit = Literal["paper", "digits"]
NUMBER_SPLITS: tuple[str, ...] = ("paper", "digits")

PAD_TOKEN = "<|pad|>"
END_TOKEN = "<|end|>"  # ends every message; the end-of-sequence token
ROLE_TOKENS = {"system": "<|system|>", "user": "<|user|>", "assistant": "<|assistant|>"}
SPECIAL_TOKENS = [PAD_TOKEN, END_TOKEN, *ROLE_TOKENS.values()]

# <|role|>content<|end|> per message; the generation prompt opens the assistant's turn.
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|' + message['role'] + '|>' + message['content'] + '<|end|>' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|assistant|>' }}{% endif %}"
)

_FORMAT_PIECES = r"\), \(|[\[\]().,\-]"
_WORDS = r" ?\p{L}+| ?[^\s\p{L}\p{N}\[\]().,\-]+|\s+(?!\S)|\s+"
_DIGIT_GROUPS = {"paper": r"\d{1,3}", "digits": r"\d"}


@dataclass(frozen=True)
class TokenizerConfig:
    """number_split: ``paper`` or ``digits`` (see the module docstring).
    word_vocab_size: the size of the byte-level vocabulary learned on words and punctuation (the
        256 bytes and the special tokens included); ``paper`` adds its 1,000 digit groups on top.
    min_frequency: a merge must be seen this often in the corpus.
    """

    number_split: NumberSplit = "paper"
    word_vocab_size: int = 1536
    min_frequency: int = 2

    def __post_init__(self):
        if self.number_split not in NUMBER_SPLITS:
            raise GptDriverError(f"unknown number split {self.number_split!r}; choose paper or digits")
        if self.word_vocab_size < 300:
            raise GptDriverError(f"word vocabulary size must be at least 300, got {self.word_vocab_size}")

    def to_dict(self) -> dict:
        return asdict(self)


def _pre_tokenizer(number_split: str):
    from tokenizers import Regex, pre_tokenizers

    pattern = f"{_FORMAT_PIECES}|{_DIGIT_GROUPS[number_split]}|{_WORDS}"
    return pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(pattern), behavior="isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )


def _digit_group_merges(vocab: dict[str, int], merges: list) -> None:
    """Add every 2- and 3-digit group ("00".."99", "100".."999") as a token, with merges from single
    digits. A 3-digit group has two merge paths (which pair merges first depends on ranks), so both
    are listed."""
    digits = "0123456789"
    for a in digits:
        for b in digits:
            vocab.setdefault(a + b, len(vocab))
            merges.append([a, b])
    for a in digits[1:]:  # integer parts have no leading zero
        for b in digits:
            for c in digits:
                vocab.setdefault(a + b + c, len(vocab))
                merges.append([a + b, c])
                merges.append([a, b + c])


def train_tokenizer(texts: Iterable[str], config: TokenizerConfig | None = None):
    """A fast tokenizer (``transformers``) trained on ``texts``, with the chat template set.

    Digits are single bytes during training, so no merge mixes digits with other characters; the
    ``paper`` split then adds its digit groups.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    config = config or TokenizerConfig()
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = _pre_tokenizer("digits")
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=config.word_vocab_size,
        min_frequency=config.min_frequency,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(texts, trainer)
    if config.number_split == "paper":
        state = json.loads(tokenizer.to_str())
        _digit_group_merges(state["model"]["vocab"], state["model"]["merges"])
        tokenizer = Tokenizer.from_str(json.dumps(state))
        tokenizer.pre_tokenizer = _pre_tokenizer("paper")
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        pad_token=PAD_TOKEN,
        eos_token=END_TOKEN,
        additional_special_tokens=list(ROLE_TOKENS.values()),
        clean_up_tokenization_spaces=False,
    )
    fast.chat_template = CHAT_TEMPLATE
    fast.padding_side = "left"
    return fast
