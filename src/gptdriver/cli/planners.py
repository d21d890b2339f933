"""Planners: the ego-status baselines, and planning a split with a language model (any model spec:
a run directory, ``embedded``, ``hf:PATH`` or ``openai:MODEL``). The decoding options are named as
:class:`~gptdriver.planners.lm.decoding.DecodingConfig`'s fields and fill it through ``config_from``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape

from gptdriver.cli.common import (
    REFLECTION,
    REFLECTION_LANES,
    REFLECTION_MARGIN,
    SAMPLES,
    TEMPERATURE,
    config_from,
    console,
    err_console,
)
from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.decoding import DEFAULT_PROPOSAL_BLEND, DecodingConfig


def baseline(
    name: str = typer.Argument(
        ...,
        help="constant-velocity (v*t), constant-acceleration (from the ego history, never reversing), "
        "lane-velocity (the current speed along the map's route centreline; frames without a map fail), "
        "ego-mlp (AD-MLP: ego history, state and command), object-mlp (ego-mlp plus the 8 nearest "
        "objects and their predicted futures), context-mlp (object-mlp plus the map's route: the lane-following "
        "rollout and the nearest lanes' offsets) or memory (what the human drove in the most similar train "
        "moment by ego status, never of the frame's own scene; --k K averages the K nearest).",
    ),
    data: Path = typer.Option(..., "--data", help="Dataset directory (made by simulate or import)."),
    out: Path = typer.Option(..., "--out", help="Predictions file to write (JSON lines, one plan per frame)."),
    split: str = typer.Option("val", "--split", help="Split to predict ('all' for every frame)."),
    train_split: str = typer.Option("train", "--train-split", help="Split the MLPs train on and the memory remembers."),
    save: Path | None = typer.Option(
        None,
        "--save",
        help="Save the trained MLP (config.json + model.safetensors) or the memory (config.json + memory.*) here.",
    ),
    load: Path | None = typer.Option(None, "--load", help="Plan with a model saved by --save instead of training one."),
    k: int | None = typer.Option(
        None,
        "--k",
        min=1,
        help="memory: plan with the mean future of the K nearest experiences (default 1: the nearest alone).",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed for weights, batches and the held-out scenes."),
    epochs: int | None = typer.Option(
        None, "--epochs", min=1, help="Most training epochs (default 200); early stopping may end sooner."
    ),
) -> None:
    """Plan a split with an ego-status baseline, training it on another split first where it learns.

    Example: gptdriver baseline ego-mlp --data runs/highway --out runs/ego-mlp.jsonl --save runs/ego-mlp
    """
    from gptdriver.dataset import load_dataset
    from gptdriver.dataset.predictions import write_predictions
    from gptdriver.planners.registry import baseline_names, planner_spec
    from gptdriver.planners.split_planning import ready_baseline

    if name not in baseline_names():
        raise GptDriverError(f"unknown baseline {name!r}; choose one of {', '.join(baseline_names())}")
    if save and load:
        raise GptDriverError("--save and --load exclude each other: --load plans with a model that is already trained")
    if (save or load) and not planner_spec(name).trainable:
        raise GptDriverError(f"{name} has nothing to train, save or load; drop --save/--load")
    dataset = load_dataset(data)
    frames = dataset.split(split)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to predict")
    planner = ready_baseline(name, dataset, train_split=train_split, load=load, k=k, seed=seed, max_epochs=epochs)
    summary = getattr(planner, "training", None)
    if summary is not None and not load:
        console.print(
            f"{name}: {summary.epochs} epochs (best {summary.best_epoch}) in {summary.seconds:.1f} s on "
            f"{summary.train_frames} frames; train loss {summary.train_loss:.4f}, val loss {summary.held_out_loss:.4f} "
            f"(on {summary.held_out_frames} held-out training frames: L2 {summary.held_out_l2_m:.3f} m)",
            highlight=False,
            soft_wrap=True,
        )
    if save:
        planner.save_pretrained(save)
        console.print(f"saved {name} to {save}", highlight=False)
    plans = planner.plan(planner.observations(frames))
    write_predictions(out, plans)
    console.print(f"wrote {len(plans)} {name} plans for split {split!r} to {out}", highlight=False)


def plan(
    model: str = typer.Option(
        ...,
        "--model",
        help="A run directory (gptdriver train), 'embedded' (the packaged checkpoint), hf:PATH or openai:MODEL.",
    ),
    data: Path = typer.Option(..., "--data", help="Dataset directory."),
    out: Path = typer.Option(
        ..., "--out", help="Predictions file (JSON lines); a rerun skips the frames already in it."
    ),
    split: str = typer.Option("val", "--split", help="Split to plan ('all' for every frame)."),
    reasoning: bool | None = typer.Option(
        None, "--reasoning/--no-reasoning", help="Ask for reasoning first (default: as the run was trained)."
    ),
    batch_size: int = typer.Option(DecodingConfig.batch_size, "--batch-size", min=1, help="Frames decoded together."),
    constrained: bool = typer.Option(
        DecodingConfig.constrained,
        "--constrained/--no-constrained",
        help="Force the trajectory's format, so every answer parses.",
    ),
    consistent_numbers: bool = typer.Option(
        DecodingConfig.consistent_numbers,
        "--consistent-numbers/--no-consistent-numbers",
        help="Constrained decoding: where the model splits a number's integer between two neighbours (8 or 9), keep "
        "its decimals near their boundary (9.01, not 9.97).",
    ),
    median_numbers: bool = typer.Option(
        DecodingConfig.median_numbers,
        "--median-numbers/--mode-numbers",
        help="Greedy constrained decoding: write each part of a number (sign, integer, decimals) at the median of the "
        "model's belief over its values, not at its most likely token (with 40 % on 8, 30 % on 9 and 30 % on 12: 9).",
    ),
    weigh_meta_actions: bool | None = typer.Option(
        DecodingConfig.weigh_meta_actions,
        "--weigh-meta-actions/--greedy-meta-action",
        help="Constrained decoding with reasoning: after the thoughts, score every meta action, "
        "write a trajectory after "
        "each likely one and answer their mean weighted by the model's belief (the text names the most likely); "
        "--greedy-meta-action follows the greedy one alone. Default: weigh, unless --sample-reasoning.",
    ),
    limit: int | None = typer.Option(None, "--limit", min=1, help="Plan only the split's first N frames."),
    sample: int | None = typer.Option(
        None,
        "--sample",
        min=1,
        help="Plan only an even spread of N frames of the split (score them with evaluate --sample N).",
    ),
    max_new_tokens: int = typer.Option(
        DecodingConfig.max_new_tokens, "--max-new-tokens", min=1, help="Free-text budget per answer."
    ),
    samples: int = SAMPLES,
    temperature: float = TEMPERATURE,
    sample_reasoning: bool = typer.Option(
        DecodingConfig.sample_reasoning,
        "--sample-reasoning",
        help="With --samples: sample each answer's reasoning too, so "
        "samples may choose other meta actions (default: one greedy reasoning that all sampled trajectories follow).",
    ),
    seed: int = typer.Option(
        DecodingConfig.seed,
        "--seed",
        help="Seed of the sampled trajectories (with each prompt, so batches do not matter).",
    ),
    dtype: str = typer.Option(
        DecodingConfig.dtype,
        "--dtype",
        help="auto (bfloat16 on GPUs and CPUs with bf16 units, else float32), float32 or bfloat16.",
    ),
    threads: int | None = typer.Option(
        DecodingConfig.threads,
        "--threads",
        min=1,
        help="CPU threads for torch while decoding, per worker (default: one for "
        "small models such as the embedded one, whose operations are too small to split; "
        "torch's choice for larger ones).",
    ),
    reflection: bool = REFLECTION,
    reflection_margin_m: float = REFLECTION_MARGIN,
    reflection_lanes: bool = REFLECTION_LANES,
    proposal_blend: float | None = typer.Option(
        DecodingConfig.proposal_blend,
        "--proposal-blend",
        min=0.0,
        max=1.0,
        help="A run trained with --proposal: the proposal's share in the plan, (1 - share) x the model's answer + "
        "share x the proposal it read (default: the shares by meta action the run saved with `experiment "
        f"proposal-blend`, else {DEFAULT_PROPOSAL_BLEND}; one share given here overrides them; 0: the answer alone).",
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        min=1,
        help="Local models on a CPU: planners decoding at once, this process and N - 1 others, each with "
        "its own copy of the model, each batch to whichever is free (default: one per CPU core, when "
        "there are at least that many batches).",
    ),
    base_url: str | None = typer.Option(
        None, "--base-url", help="openai: models: an OpenAI-compatible server (vLLM, llama.cpp, gptdriver serve)."
    ),
    concurrency: int | None = typer.Option(
        None, "--concurrency", min=1, help="openai: models: requests in flight at once (default 8)."
    ),
    retry_failed: bool = typer.Option(
        True,
        "--retry-failed/--keep-failed",
        help="A rerun plans again the frames whose request failed in transit "
        "(network, HTTP 5xx, timeout, refused key); "
        "--keep-failed leaves them as failures. Failures of the model's answer are always final.",
    ),
    memory_data: Path | None = typer.Option(
        None,
        "--memory",
        help="A dataset whose train split the experience memory is rebuilt from, for a run trained with "
        "--memory K (default: the memory saved in the run, of the frames it was trained on).",
    ),
) -> None:
    """Plan a split with a language model, resumably (a rerun skips frames already done).

    --model takes a run directory, hf:PATH, 'embedded', or openai:MODEL (the OpenAI API, or any
    OpenAI-compatible server with --base-url; the key comes from OPENAI_API_KEY). For openai:
    models, a ledger of tokens and cost sits beside the predictions (OUT.ledger.jsonl), so a rerun
    never pays twice for a frame. A request that failed in transit is stored as a failure, the
    command exits 1 saying how many, and a rerun retries those frames.

    Batched greedy decoding with a KV cache, the trajectory constrained to its format and each of
    its numbers written at the median of the model's belief. After the greedy thoughts, every meta
    action is scored, a trajectory written after each likely one, and the answer is their mean
    weighted by the model's belief (about 1.7x greedy's time; --greedy-meta-action follows the
    greedy meta action alone). With --samples K the reasoning is written once and the trajectory
    sampled K times from the same cache; the answer keeps their median (K times the trajectory's
    decoding cost; on the shipped checkpoint it scores as greedy does). Each frame's record holds
    the trajectory (null and the reason when the answer did not parse), the text, token counts and
    latency. Self-reflection (on; --no-reflection) re-plans answers that collide with an object's
    predicted future; the summary counts how often it fired and changed the plan.

    Example: gptdriver plan --model runs/lm --data runs/highway --split val --out runs/lm-val.jsonl
    """
    decoding = config_from(DecodingConfig, locals())
    from rich.progress import Progress

    from gptdriver.planners.lm.run import configure_torch
    from gptdriver.planners.planning import transport_failure_message
    from gptdriver.planners.spec import LANGUAGE_MODELS, parse_model_spec
    from gptdriver.planners.split_planning import plan_split, planned_frames

    spec = parse_model_spec(model, LANGUAGE_MODELS)
    if spec.is_openai and samples > 1:
        raise GptDriverError("--samples works with local models; openai: models decode on their server")
    if spec.is_openai and workers is not None and workers > 1:
        raise GptDriverError("--workers is for local models; openai: models take --concurrency")
    configure_torch(threads)
    frames = planned_frames(data, split, limit=limit, sample=sample)
    with Progress(console=err_console) as progress:
        task = progress.add_task("planning", total=len(frames))
        progress.advance(task, 0)
        run = plan_split(
            spec,
            frames,
            out,
            decoding,
            reasoning=reasoning,
            workers=workers,
            base_url=base_url,
            concurrency=concurrency,
            retry_failed=retry_failed,
            memory_data=memory_data,
            on_batch=lambda plans: progress.advance(task, len(plans)),
        )
    console.print(run.summary(), highlight=False, soft_wrap=True)
    if run.usage() is not None:
        console.print(escape(run.usage()), highlight=False, soft_wrap=True)
    failed = transport_failure_message(run.outcome, f"the same 'gptdriver plan' command with --out {out}")
    if failed:
        raise GptDriverError(failed)
