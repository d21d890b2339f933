"""Language: prompts, reasoning targets, fine-tuning files, tokens. The prompt options are named
as :class:`~gptdriver.language.prompts.PromptConfig`'s fields and fill it through ``config_from``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from gptdriver.cli.common import (
    FULL_PREDICTION,
    INDEX,
    MAP,
    MEMORY,
    MOTION_HINT,
    NO_REASONING,
    PERCEPTION_RANGE,
    PROPOSAL,
    SPLIT_ALL,
    SYSTEM_PROMPT,
    SYSTEM_VARIANT,
    TOKEN,
    config_from,
    console,
)
from gptdriver.errors import GptDriverError
from gptdriver.language.prompts import PromptConfig, PromptEncoder


def export(
    data: Path = typer.Argument(..., help="A dataset directory."),
    fmt: str = typer.Option(
        "openai",
        "--format",
        help="openai: OpenAI chat fine-tuning JSONL (messages only); hf: the same chat JSONL plus each "
        "frame's token and scene_id, for Hugging Face datasets.",
    ),
    out: Path = typer.Option(..., "--out", help="The JSONL file to write."),
    split: str = typer.Option("train", "--split", help="Which split to export (train, val or all)."),
    fraction: float = typer.Option(1.0, "--fraction", help="Export this share of the split's scenes (few-shot runs)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the scene sample for --fraction."),
    no_reasoning: bool = NO_REASONING,
    system_prompt_path: Path | None = SYSTEM_PROMPT,
    system_variant: str = SYSTEM_VARIANT,
    perception_range_m: float = PERCEPTION_RANGE,
    full_prediction: bool = FULL_PREDICTION,
    motion_hint: bool = MOTION_HINT,
    map_section: bool = MAP,
    price_per_million: float = typer.Option(
        8.0, "--price-per-million", help="USD per million training tokens, for the cost estimate (gpt-3.5-turbo: 8)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """Write fine-tuning examples (system, user, assistant) of a dataset split, one JSON per line.

    Prints the token counts (GPT-3.5's cl100k tokenizer) and the estimated cost of one training epoch.
    Example: gptdriver export data/nuscenes --format openai --split train --fraction 0.1 --out train10.jsonl
    """
    options = locals()  # the prompt options, by PromptConfig field
    from gptdriver.dataset import load_dataset
    from gptdriver.language.export import check_format, export_chat_jsonl, training_frames
    from gptdriver.language.tokens import load_tokenizer

    check_format(fmt)
    if price_per_million < 0:
        raise GptDriverError(f"--price-per-million must be zero or more, got {price_per_million}")
    encoder = PromptEncoder(config_from(PromptConfig, options))
    frames = training_frames(load_dataset(data), split, fraction, seed)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to export")
    tokenizer = load_tokenizer("cl100k")
    summary = export_chat_jsonl(
        frames, out, fmt, encoder, reasoning=not no_reasoning, tokenizer=tokenizer, overwrite=overwrite, progress=True
    )
    kind = "trajectory-only" if no_reasoning else "reasoning"
    console.print(
        f"wrote {summary.examples} {fmt} {kind} examples from {summary.scenes} scenes of split {split!r} to {out}",
        highlight=False,
    )
    if summary.skipped_incomplete:
        console.print(
            f"skipped {len(summary.skipped_incomplete)} frames whose human future is incomplete", highlight=False
        )
    t = summary.tokens
    console.print(
        f"tokens ({tokenizer.name}): system {t.system:,}, user {t.user:,}, assistant {t.assistant:,}, "
        f"message framing {t.framing:,}; total {t.total:,} ({summary.mean_tokens():.0f} per example)",
        highlight=False,
    )
    console.print(
        f"estimated training cost: ${summary.cost_per_epoch(price_per_million):,.2f} per epoch "
        f"at ${price_per_million:.2f} per million tokens",
        highlight=False,
    )


def prompt(
    data: Path = typer.Argument(..., help="A dataset directory."),
    index: int | None = INDEX,
    token: str | None = TOKEN,
    split: str | None = SPLIT_ALL,
    no_reasoning: bool = NO_REASONING,
    system_prompt_path: Path | None = SYSTEM_PROMPT,
    system_variant: str = SYSTEM_VARIANT,
    perception_range_m: float = PERCEPTION_RANGE,
    full_prediction: bool = FULL_PREDICTION,
    motion_hint: bool = MOTION_HINT,
    map_section: bool = MAP,
    memory_k: int = MEMORY,
    proposal: str | None = PROPOSAL,
) -> None:
    """Print the system, user and assistant (target) messages of one frame, exactly as exported."""
    options = locals()  # the prompt options, by PromptConfig field
    from gptdriver.dataset import load_dataset
    from gptdriver.errors import FrameError
    from gptdriver.language.chat import build_chat, chat_prompt
    from gptdriver.language.lookup import pick_frame
    from gptdriver.planners.prompt_tools import PromptTools

    dataset = load_dataset(data)
    frame = pick_frame(dataset, index=index, token=token, split=split)
    config = config_from(PromptConfig, options)
    encoder = PromptTools.of_dataset(config, dataset).encoder(config)
    request = chat_prompt(frame.observation, encoder, reasoning=not no_reasoning)
    try:
        assistant = build_chat(frame, encoder, reasoning=not no_reasoning).assistant
    except FrameError as exc:
        assistant = f"(no target: {exc.problem})"
    for role, text in (("system", request.system), ("user", request.user), ("assistant", assistant)):
        typer.echo(f"===== {role} ({frame.token}) =====")
        typer.echo(text)


def tokens(
    data: Path = typer.Argument(..., help="A dataset directory."),
    index: int | None = INDEX,
    token: str | None = TOKEN,
    split: str | None = SPLIT_ALL,
    tokenizer: str = typer.Option(
        "cl100k", "--tokenizer", help="cl100k (GPT-3.5's tokenizer, offline) or a directory holding tokenizer.json."
    ),
    show_pieces: bool = typer.Option(
        False, "--pieces", help="Also print each message cut into tokens, with | between."
    ),
    no_reasoning: bool = NO_REASONING,
    system_prompt_path: Path | None = SYSTEM_PROMPT,
    system_variant: str = SYSTEM_VARIANT,
    perception_range_m: float = PERCEPTION_RANGE,
    full_prediction: bool = FULL_PREDICTION,
    motion_hint: bool = MOTION_HINT,
    map_section: bool = MAP,
    memory_k: int = MEMORY,
    proposal: str | None = PROPOSAL,
) -> None:
    """How a tokenizer cuts one frame's prompt: tokens per section, and the split of each coordinate.

    GPT-Driver's insight: "23.17" becomes "23" "." "17", so the model writes metres, then centimetres.
    """
    options = locals()  # the prompt options, by PromptConfig field
    from rich.table import Table

    from gptdriver.dataset import load_dataset
    from gptdriver.language.chat import build_chat
    from gptdriver.language.lookup import pick_frame
    from gptdriver.language.tokens import coordinate_pieces, load_tokenizer, section_token_counts
    from gptdriver.planners.prompt_tools import PromptTools

    text_tokenizer = load_tokenizer(tokenizer)
    dataset = load_dataset(data)
    frame = pick_frame(dataset, index=index, token=token, split=split)
    config = config_from(PromptConfig, options)
    encoder = PromptTools.of_dataset(config, dataset).encoder(config)
    example = build_chat(frame, encoder, reasoning=not no_reasoning)
    table = Table(title=f"{frame.token}: tokens per section ({text_tokenizer.name})", title_justify="left")
    for column in ("role", "section", "tokens", "characters"):
        table.add_column(column, justify="right" if column in ("tokens", "characters") else "left")
    counts = section_token_counts(text_tokenizer, example)
    for count in counts:
        table.add_row(count.role, count.section, str(count.tokens), str(count.characters))
    table.add_row("all", "", str(sum(c.tokens for c in counts)), str(sum(c.characters for c in counts)), style="bold")
    console.print(table)
    typer.echo("target trajectory coordinates, as tokens:")
    trajectory_start = max(example.assistant.rfind("["), 0)
    for number, pieces in coordinate_pieces(text_tokenizer, example.assistant, start=trajectory_start):
        typer.echo(f"  {number:>7} -> " + " ".join(json.dumps(p) for p in pieces))
    if show_pieces:
        for role, text in (("system", example.system), ("user", example.user), ("assistant", example.assistant)):
            typer.echo(f"===== {role}, cut into tokens =====")
            typer.echo("|".join(p.text for p in text_tokenizer.pieces(text)))
