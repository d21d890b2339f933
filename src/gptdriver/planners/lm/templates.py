"""Chat prompts as token ids for local models, the same way for training and for planning.

A prompt is the tokenizer's chat template applied to the system and user messages with the
assistant's turn opened (``add_generation_prompt``); the answer is the assistant text's tokens
followed by the end-of-sequence token. Training concatenates the two and generation starts from
exactly the prompt ids, so the model sees the same tokens in both. Tokenizers without a chat
template get a plain ``System: / User: / Assistant:`` template, with a warning, and keep it when
saved.
"""

from __future__ import annotations

import warnings

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import ChatPrompt

PLAIN_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ message['role'] | capitalize }}: {{ message['content'] }}\n\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}Assistant: {% endif %}"
)


def ensure_chat_template(tokenizer, source: str) -> bool:
    """Give ``tokenizer`` the plain template when it has none (warning once); also a padding token
    (its end-of-sequence token) when it has none. Returns True when the plain template was set."""
    if tokenizer.eos_token_id is None:
        raise GptDriverError(f"{source}: the tokenizer has no end-of-sequence token; cannot mark where answers end")
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.eos_token
    if getattr(tokenizer, "chat_template", None):
        return False
    warnings.warn(
        f"{source}: the tokenizer has no chat template; using a plain 'System: / User: / Assistant:' template",
        stacklevel=2,
    )
    tokenizer.chat_template = PLAIN_CHAT_TEMPLATE
    return True


def prompt_ids(tokenizer, prompt: ChatPrompt) -> list[int]:
    """The prompt's tokens, ending where the assistant's answer begins."""
    encoded = tokenizer.apply_chat_template(
        prompt.messages(), add_generation_prompt=True, tokenize=True, return_dict=True
    )
    return list(encoded["input_ids"])


def answer_ids(tokenizer, text: str) -> list[int]:
    """The answer's tokens and the end-of-sequence token."""
    return text_ids(tokenizer, text) + [tokenizer.eos_token_id]


def text_ids(tokenizer, text: str) -> list[int]:
    """The tokens of (part of) an answer, tokenized whole as training tokenizes it, nothing added."""
    return list(tokenizer(text, add_special_tokens=False)["input_ids"])


def shared_prefix_ids(tokenizer, system: str) -> list[int]:
    """The tokens every prompt with this system message starts with (system turn, the user turn's
    opening): the common part of two prompts that differ only in the user message."""
    first = prompt_ids(tokenizer, ChatPrompt(system=system, user="a"))
    second = prompt_ids(tokenizer, ChatPrompt(system=system, user="b"))
    length = 0
    for a, b in zip(first, second):
        if a != b:
            break
        length += 1
    return first[:length]
