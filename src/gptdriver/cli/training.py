"""Training: fine-tune a local language model (``train``, from one :class:`TrainingConfig` made of
its options), or an OpenAI model through its fine-tuning API (``finetune-openai``)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import typer

from gptdriver.cli.common import (
    FULL_PREDICTION,
    MAP,
    MOTION_HINT,
    NO_REASONING,
    PERCEPTION_RANGE,
    SYSTEM_PROMPT,
    SYSTEM_VARIANT,
    config_from,
    console,
    err_console,
)
from gptdriver.errors import GptDriverError
from gptdriver.language.prompts import PromptConfig


def train(
    data: Path = typer.Option(..., "--data", help="Dataset directory; trains on its train split."),
    model: str = typer.Option(
        "embedded",
        "--model",
        help="'embedded' (the small embedded model: fine-tunes the shipped checkpoint, or "
        "--from-scratch) or hf:PATH (a local causal-LM directory or hub id, fine-tuned).",
    ),
    out: Path = typer.Option(..., "--out", help="Run directory: model, tokenizer, config, checkpoints, logs, metrics."),
    fraction: float = typer.Option(1.0, "--fraction", help="Share of train scenes to use (sampled by scene, seeded)."),
    epochs: float = typer.Option(3.0, "--epochs", help="Passes over the training frames."),
    max_steps: int | None = typer.Option(
        None, "--max-steps", min=1, help="Optimizer steps in all (wins over --epochs)."
    ),
    max_minutes: float | None = typer.Option(
        None, "--max-minutes", help="Stop cleanly after this long, saving a usable model."
    ),
    fit_to_time: bool = typer.Option(
        False,
        "--fit-to-time",
        help="Fit the learning-rate schedule to --max-minutes, so the run ends annealed at its "
        "deadline (measured speed; the fitted step count is saved, and a resume finishes it).",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed for the scene sample, weights and batches."),
    reasoning: bool = typer.Option(
        True, "--reasoning/--no-reasoning", help="Targets with thoughts and meta action, or the trajectory alone."
    ),
    lora: bool = typer.Option(True, "--lora/--full", help="hf: models: LoRA adapters or full fine-tuning."),
    batch_size: int = typer.Option(8, "--batch-size", help="Examples per step (per device)."),
    learning_rate: float | None = typer.Option(
        None,
        "--lr",
        help="Learning rate (default 1e-3 a new embedded model, 3e-4 the embedded model fine-tuned "
        "from a checkpoint, 2e-4 LoRA, 5e-5 full).",
    ),
    resume: bool = typer.Option(
        True, "--resume/--no-resume", help="Continue an existing run from its last checkpoint, or start it over."
    ),
    init_from: str | None = typer.Option(
        None,
        "--init-from",
        help="Embedded: a finished run to start from ('embedded', the shipped checkpoint, is the default).",
    ),
    from_scratch: bool = typer.Option(
        False, "--from-scratch", help="Embedded: start from random weights and a new tokenizer."
    ),
    number_split: str | None = typer.Option(
        None,
        "--number-split",
        help="New embedded tokenizer (with --from-scratch): 'paper' (23.17 -> 23 . 17, the default) or "
        "'digits' (one token per digit).",
    ),
    size: str | None = typer.Option(
        None,
        "--size",
        help="New embedded model (with --from-scratch): tiny (smoke tests), small (3.6 M parameters, the "
        "default) or medium (11 M).",
    ),
    motion_hint: bool | None = typer.Option(
        None,
        "--motion-hint/--no-motion-hint",
        help="Put the constant-velocity rollout in the prompt (not in the paper; "
        "default: as the starting run was trained, else off).",
    ),
    map_section: bool | None = typer.Option(
        None,
        "--map/--no-map",
        help="Put the map section (the route's lane-following rollout, the adjacent lanes' "
        "offsets) in the prompt (not in the paper; default: as the starting run was trained, else off).",
    ),
    memory_k: int | None = typer.Option(
        None,
        "--memory",
        min=0,
        help="Put the K past scenes of the train split most similar by ego status, and what the human drove "
        "there, in the prompt (never the frame's own scene; Agent-Driver's memory). Saved in the run. "
        "0: none (default: as the starting run was trained, rebuilt from these train frames; else none).",
    ),
    proposal: str | None = typer.Option(
        None,
        "--proposal",
        help="Put this learned baseline's trajectory in the prompt (ego-mlp, context-mlp...): out of fold on "
        "the train frames (5 folds by scene), so the model learns how far to trust it. Saved in the run. "
        "'none': no proposal (default: as the starting run was trained, refitted on these train frames; else none).",
    ),
    number_loss_weight: float = typer.Option(
        0.0,
        "--number-loss",
        help="Add this weight times a regression loss on the trajectory's number tokens: the "
        "Huber loss, in metres, of each number token's expected value under the model's belief against the truth "
        "(not in the paper; 0: cross entropy alone; the validation loss stays the cross entropy).",
    ),
    bf16: bool | None = typer.Option(
        None, "--bf16/--no-bf16", help="bfloat16 mixed precision (default: where the GPU or CPU makes it fast)."
    ),
    system_variant: str | None = typer.Option(
        None, "--system", help="System message: full or short (default short for embedded, full for hf:)."
    ),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."
    ),
) -> None:
    """Fine-tune a local language model to plan (LM loss on the answers, prompt tokens masked).

    The targets are GPT-Driver's answers: reasoning and the human trajectory (or the trajectory
    alone with --no-reasoning). Checkpoints go to RUN/checkpoints and TensorBoard logs to RUN/logs;
    rerunning the same command
    resumes a killed or time-limited run. Runs under 'accelerate launch' for several GPUs.
    The embedded model starts from the shipped checkpoint (its tokenizer and size), as the paper
    fine-tunes a pretrained GPT; --from-scratch trains a new one (--size, --number-split).

    The learning rate warms up, then decays along a cosine to 0 at the last step. --max-minutes
    alone stops wherever the time runs out, often at a high learning rate (a rerun continues);
    with --fit-to-time the schedule ends at the deadline instead, which scores better when time,
    not data, is the limit.

    Example: gptdriver train --data runs/highway --model embedded --out runs/lm --epochs 5 --max-minutes 30
    Example: gptdriver train --data runs/highway --out runs/lm --epochs 6 --max-minutes 15 --fit-to-time
    """
    options = locals()  # the training options, by TrainingConfig field
    from gptdriver.planners.lm.embedded import embedded_size
    from gptdriver.planners.lm.run import configure_torch, embedded_start
    from gptdriver.planners.lm.training import TrainingConfig, train_language_model
    from gptdriver.planners.spec import TRAINABLE, parse_model_spec

    parse_model_spec(model, TRAINABLE)
    configure_torch(threads)
    start = embedded_start(from_scratch, init_from) if model == "embedded" else None
    if start is not None and (size is not None or number_split is not None):
        raise GptDriverError(
            f"--size and --number-split describe a new model, but training starts from {start}; add --from-scratch"
        )
    config = config_from(
        TrainingConfig,
        options,
        number_split=number_split or "paper",
        embedded=embedded_size(size or "small"),
        init_from=start,
    )
    result = train_language_model(data, out, config, resume=resume, console=err_console)
    m = result.metrics
    if result.resumed_from:
        console.print(f"resumed from {result.resumed_from}", highlight=False)
    evaluation = "".join(
        f", {label} {m[key]:.3f}" for key, label in (("eval_loss", "val loss"), ("eval_l2", "val L2 m")) if key in m
    )
    console.print(
        f"trained {m['parameters']:,} parameters ({m['trainable_parameters']:,} trainable) "
        f"on {m['train_frames']} frames: "
        f"step {m['steps']}/{m['max_steps']}, train loss {m['train_loss']:.3f}{evaluation}, "
        f"{m['train_tokens_per_second']:.0f} tokens/s"
        + ("; stopped at the time limit (rerun to continue)" if m["stopped_by_time_limit"] else "")
        + f"; wrote {result.run_dir}",
        highlight=False,
        soft_wrap=True,
    )


def finetune_openai(
    data: Path = typer.Option(..., "--data", help="Dataset directory to fine-tune on."),
    model: str = typer.Option(
        "gpt-4o-mini-2024-07-18", "--model", help="Base model to tune (one OpenAI allows fine-tuning of)."
    ),
    out: Path = typer.Option(..., "--out", help="Run directory: train.jsonl and openai_job.json (the job's record)."),
    split: str = typer.Option("train", "--split", help="Split to fine-tune on."),
    fraction: float = typer.Option(1.0, "--fraction", help="Tune on this share of the split's scenes (few-shot)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the scene sample and of the fine-tuning job."),
    suffix: str | None = typer.Option(None, "--suffix", help="Up to 64 characters added to the tuned model's name."),
    n_epochs: int | None = typer.Option(None, "--n-epochs", help="Training epochs (default: OpenAI chooses)."),
    base_url: str | None = typer.Option(None, "--base-url", help="An OpenAI-compatible API instead of OpenAI's."),
    poll_seconds: float = typer.Option(30.0, "--poll-seconds", min=0.0, help="Seconds between status checks."),
    no_wait: bool = typer.Option(False, "--no-wait", help="Start the job and return; rerun the command to poll it."),
    no_reasoning: bool = NO_REASONING,
    system_prompt_path: Path | None = SYSTEM_PROMPT,
    system_variant: str = SYSTEM_VARIANT,
    perception_range_m: float = PERCEPTION_RANGE,
    full_prediction: bool = FULL_PREDICTION,
    motion_hint: bool = MOTION_HINT,
    map_section: bool = MAP,
) -> None:
    """Fine-tune an OpenAI model on a dataset, as the paper did, and record the tuned model's id.

    Exports the split as chat JSONL, uploads it, creates the job and polls it until it ends.

    Every step is recorded in OUT/openai_job.json: rerunning the same command resumes, polling the
    recorded job rather than starting another. The key is read from OPENAI_API_KEY only.

    Example: gptdriver finetune-openai --data runs/highway --out runs/ft-10pct --fraction 0.1
    """
    prompt_config = config_from(PromptConfig, locals())  # checks the prompt options
    from gptdriver.planners.lm.openai_finetune import OpenAIFinetuneConfig, finetune_openai

    prompt = {
        **asdict(prompt_config),
        "system_prompt_path": str(system_prompt_path.resolve()) if system_prompt_path else None,
    }
    settings = OpenAIFinetuneConfig(
        data=str(data.resolve()),
        model=model,
        split=split,
        fraction=fraction,
        seed=seed,
        suffix=suffix,
        n_epochs=n_epochs,
        reasoning=not no_reasoning,
        prompt=prompt,
    )
    finetune_openai(
        settings,
        out,
        base_url=base_url,
        wait=not no_wait,
        poll_seconds=poll_seconds,
        echo=lambda line: console.print(line, highlight=False, soft_wrap=True),
    )
