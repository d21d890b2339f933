"""Fine-tuning files: chat JSONL for the OpenAI fine-tuning API or for Hugging Face ``datasets``.

Both formats hold one example per line with ``messages`` = system, user, assistant. ``openai``
lines hold nothing else (the API rejects unknown keys); ``hf`` lines also carry the frame's
``token`` and ``scene_id`` so training runs can trace every example back to its frame.

Token counts use GPT-3.5's tokenizer (cl100k_base, offline). A chat example costs its content
tokens plus a few tokens of message framing; we add OpenAI's published estimate of 3 per message
and 3 per example, so the totals estimate what one training epoch is billed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gptdriver.dataset import Dataset, sample_scenes
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.io import atomic_output
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptEncoder
from gptdriver.language.reasoning import ReasoningConfig
from gptdriver.language.tokens import TextTokenizer

EXPORT_FORMATS = ("openai", "hf")
# USD per million training tokens for fine-tuning gpt-3.5-turbo, the model the paper tuned.
DEFAULT_PRICE_PER_MILLION = 8.0
TOKENS_PER_MESSAGE = 3
TOKENS_PER_EXAMPLE = 3


@dataclass
class TokenTotals:
    """Token counts summed over the examples of an export."""

    system: int = 0
    user: int = 0
    assistant: int = 0
    framing: int = 0

    @property
    def total(self) -> int:
        return self.system + self.user + self.assistant + self.framing


@dataclass
class ExportSummary:
    path: Path
    format: str
    examples: int
    scenes: int
    skipped_incomplete: list[str] = field(default_factory=list)  # tokens of frames without a full future
    tokens: TokenTotals | None = None

    def mean_tokens(self) -> float:
        return self.tokens.total / self.examples if self.tokens and self.examples else 0.0

    def cost_per_epoch(self, price_per_million: float) -> float:
        return self.tokens.total * price_per_million / 1e6 if self.tokens else 0.0


def check_format(fmt: str) -> str:
    if fmt not in EXPORT_FORMATS:
        raise GptDriverError(f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    return fmt


def training_frames(dataset: Dataset, split: str | None, fraction: float = 1.0, seed: int = 0) -> list[Frame]:
    """The frames of a split, or a seeded share of its scenes (whole scenes, never parts of one)."""
    frames = dataset.split(split)
    if fraction == 1.0:
        return frames
    chosen = set(sample_scenes([f.scene_id for f in frames], fraction, seed))
    return [f for f in frames if f.scene_id in chosen]


def export_chat_jsonl(
    frames: Sequence[Frame],
    out: str | Path,
    fmt: str = "openai",
    encoder: PromptEncoder | None = None,
    reasoning: bool = True,
    reasoning_config: ReasoningConfig | None = None,
    tokenizer: TextTokenizer | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> ExportSummary:
    """Write one chat example per frame to ``out`` (JSONL), atomically.

    Frames whose human future is incomplete have no target and are skipped (their tokens are in the
    summary). With a ``tokenizer``, the summary counts tokens per role.
    """
    check_format(fmt)
    encoder = encoder or PromptEncoder()
    out = Path(out)
    if out.exists() and not overwrite:
        raise GptDriverError(f"{out} already exists; pass --overwrite to replace it")
    complete = [f for f in frames if np.all(f.truth.future_mask)]
    summary = ExportSummary(
        path=out,
        format=fmt,
        examples=len(complete),
        scenes=len({f.scene_id for f in complete}),
        skipped_incomplete=[f.token for f in frames if not np.all(f.truth.future_mask)],
        tokens=TokenTotals() if tokenizer else None,
    )
    iterable: Iterable[Frame] = complete
    if progress:
        from rich.progress import track

        iterable = track(complete, description=f"writing {out.name}", transient=True)
    system_tokens: dict[str, int] = {}
    try:
        with atomic_output(out) as partial, partial.open("w", encoding="utf-8") as handle:
            for frame in iterable:
                example = build_chat(frame, encoder, reasoning=reasoning, reasoning_config=reasoning_config)
                row: dict = {"messages": example.messages()}
                if fmt == "hf":
                    row.update(token=frame.token, scene_id=frame.scene_id)
                handle.write(json.dumps(row, ensure_ascii=False) + "\n")
                if tokenizer is not None and summary.tokens is not None:
                    if example.system not in system_tokens:  # the same for every frame: count it once
                        system_tokens[example.system] = len(tokenizer.encode(example.system))
                    summary.tokens.system += system_tokens[example.system]
                    summary.tokens.user += len(tokenizer.encode(example.user))
                    summary.tokens.assistant += len(tokenizer.encode(example.assistant))
                    summary.tokens.framing += 3 * TOKENS_PER_MESSAGE + TOKENS_PER_EXAMPLE
    except OSError as exc:
        raise GptDriverError(f"cannot write {out}: {exc.strerror or exc}") from None
    return summary
