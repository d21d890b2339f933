"""The paper's experiments: the few-shot study (Table 2) and in-context learning (Table 3); fitting a
run's proposal blend."""

from __future__ import annotations

from pathlib import Path

import typer

from gptdriver.cli.common import COLLISION_HELP, CONVENTION_HELP, SAMPLES, TEMPERATURE, err_console, say, warn


def few_shot(
    data: Path = typer.Option(
        ..., "--data", help="Dataset directory; methods train on shares of its train split, plan its val split."
    ),
    out: Path = typer.Option(
        ..., "--out", help="Experiment directory; rerunning into it resumes (finished cells are kept)."
    ),
    fractions: str = typer.Option(
        "0.01,0.1,0.5,1.0", "--fractions", help="Shares of the train scenes, comma-separated, each in (0, 1]."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the scene samples and of every method's training."),
    model: str = typer.Option(
        "embedded", "--model", help="The language model to fine-tune: 'embedded', hf:PATH, or 'none' (baselines only)."
    ),
    from_scratch: bool = typer.Option(
        False, "--from-scratch", help="Train the embedded model from random weights, not from the shipped checkpoint."
    ),
    epochs: float = typer.Option(3.0, "--epochs", help="Language-model passes over each fraction's frames."),
    max_minutes_per_run: float | None = typer.Option(
        None, "--max-minutes-per-run", help="Stop each language-model training after this long (a rerun continues it)."
    ),
    fit_to_time: bool = typer.Option(
        False,
        "--fit-to-time",
        help="Fit each language-model training's schedule to --max-minutes-per-run, so it ends "
        "annealed at its deadline (as train --fit-to-time).",
    ),
    baselines: str | None = typer.Option(
        None,
        "--baselines",
        help="Baselines to include, comma-separated (default: all; analytic ones are reference rows).",
    ),
    mlp_epochs: int | None = typer.Option(
        None, "--mlp-epochs", min=1, help="Most epochs of the MLP baselines (default 200, early stopping)."
    ),
    reasoning: bool = typer.Option(
        True,
        "--reasoning/--no-reasoning",
        help="Language-model targets with thoughts and meta action, or the trajectory alone.",
    ),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Language-model training examples per step."),
    plan_batch_size: int = typer.Option(
        32, "--plan-batch-size", min=1, help="Frames the language model plans together."
    ),
    max_new_tokens: int | None = typer.Option(
        None, "--max-new-tokens", min=1, help="Language-model free-text budget per answer (default 384)."
    ),
    convention: str = typer.Option("uniad", "--convention", help=CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=COLLISION_HELP),
    samples: int = SAMPLES,
    temperature: float = TEMPERATURE,
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."
    ),
) -> None:
    """The paper's few-shot study (Table 2): the language model and the baselines trained on the same
    shares of the data.

    Every method plans and is scored on the whole val split. Each fraction's train scenes are sampled
    once (by scene, seeded) and every method trains on exactly those frames; the analytic baselines
    need no training and appear as reference rows. Writes
    OUT/few_shot.md (avg L2, avg collision and invalid share per method and fraction, as Table 2),
    OUT/few_shot.json (every number) and OUT/few_shot.png (avg L2 and collision against the fraction).
    Every cell is stored in OUT/runs/ when done: a rerun skips finished cells and resumes the
    language-model training from its last checkpoint.

    Example: gptdriver experiment few-shot --data runs/highway --fractions 0.1,0.5,1.0
    --max-minutes-per-run 20 --out runs/few-shot
    """
    from gptdriver.experiments.common import parse_fractions
    from gptdriver.experiments.few_shot import FewShotConfig, run_few_shot
    from gptdriver.planners.lm.run import configure_torch, embedded_start
    from gptdriver.planners.lm.training import TrainingConfig
    from gptdriver.planners.spec import TRAINABLE, parse_model_spec

    configure_torch(threads)
    language_model = None
    if model != "none":
        parse_model_spec(model, TRAINABLE)
        # As the paper fine-tunes a pretrained GPT on each share, the embedded model starts from the shipped checkpoint.
        start = embedded_start(from_scratch) if model == "embedded" else None
        # eval_frames=0: no planning during training; the experiment plans the whole val split after it.
        language_model = TrainingConfig(
            model=model,
            epochs=epochs,
            reasoning=reasoning,
            batch_size=batch_size,
            eval_frames=0,
            init_from=start,
        )
    names = None if baselines is None else tuple(n.strip() for n in baselines.split(",") if n.strip())
    config = FewShotConfig(
        fractions=parse_fractions(fractions),
        seed=seed,
        baselines=names,
        language_model=language_model,
        max_minutes_per_run=max_minutes_per_run,
        fit_to_time=fit_to_time,
        mlp_epochs=mlp_epochs,
        convention=convention,
        collision=collision,
        plan_batch_size=plan_batch_size,
        max_new_tokens=max_new_tokens,
        samples=samples,
        temperature=temperature,
    )
    result = run_few_shot(data, out, config, console=err_console, echo=say)
    say(
        f"{result.computed} cells computed, {result.reused} done before; "
        f"wrote {result.markdown}, {result.metrics} and {result.chart}"
    )


def icl(
    data: Path = typer.Option(..., "--data", help="Dataset directory: exemplars come from its train split."),
    model: str = typer.Option(
        ...,
        "--model",
        help="The model prompted with exemplars: openai:MODEL (with --base-url for a compatible server), "
        "hf:PATH, a run directory of 'gptdriver train', or 'embedded'.",
    ),
    out: Path = typer.Option(
        ..., "--out", help="Experiment directory; rerunning into it skips the frames already planned."
    ),
    k: int = typer.Option(
        3, "--k", min=1, help="Exemplars per prompt (GPT-3.5's context held at most 5 in the paper)."
    ),
    selection: str = typer.Option(
        "nearest",
        "--selection",
        help="nearest: the train frames nearest in ego status (Agent-Driver's memory); random: seeded draws.",
    ),
    finetuned: str | None = typer.Option(
        None, "--finetuned", help="A fine-tuned model to compare with (the same kinds of spec as --model)."
    ),
    limit: int | None = typer.Option(None, "--limit", min=1, help="Plan only the first N frames of the split."),
    base_url: str | None = typer.Option(
        None, "--base-url", help="OpenAI-compatible server for openai: models, e.g. http://127.0.0.1:8000/v1."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the random exemplar draws."),
    split: str = typer.Option("val", "--split", help="Split to plan."),
    reasoning: bool | None = typer.Option(
        None,
        "--reasoning/--no-reasoning",
        help="Ask for reasoning first (default: as a run was trained; on for openai:).",
    ),
    batch_size: int = typer.Option(
        8, "--batch-size", min=1, help="Frames per batch of requests; each batch is saved when answered."
    ),
    max_new_tokens: int | None = typer.Option(
        None, "--max-new-tokens", min=1, help="Local models' free-text budget per answer (default 384)."
    ),
    convention: str = typer.Option("uniad", "--convention", help=CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=COLLISION_HELP),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."
    ),
) -> None:
    """The paper's in-context learning study (Table 3): a model prompted with k solved train frames,
    against fine-tuning.

    Each frame's prompt holds its k exemplars (prompt and target answer) as earlier chat turns; the
    fine-tuned model (--finetuned) is prompted plainly, on the same frames.

    Writes OUT/icl.md (Table 3: L2 and collision at 1/2/3 s and avg, invalid share and prompt length per
    method), OUT/icl.json, and report.md, metrics.json and charts for both. Plans are appended as each
    batch is answered: a rerun skips frames already planned (and OpenAI answers are kept in a ledger,
    so none is paid for twice). The small embedded model has no in-context ability; the output says so.

    Example: gptdriver experiment icl --data runs/highway --model openai:gpt-4o-mini --k 3
    --finetuned runs/lm --limit 200 --out runs/icl
    """
    from gptdriver.experiments.icl import ICLConfig, run_icl
    from gptdriver.planners.lm.run import configure_torch

    configure_torch(threads)
    config = ICLConfig(
        model=model,
        k=k,
        selection=selection,
        seed=seed,
        finetuned=finetuned,
        split=split,
        limit=limit,
        base_url=base_url,
        reasoning=reasoning,
        batch_size=batch_size,
        max_new_tokens=max_new_tokens,
        convention=convention,
        collision=collision,
    )

    def echo(line: str) -> None:
        if line.startswith("warning: "):
            warn(line[len("warning: ") :])
        else:
            say(line)

    result = run_icl(data, out, config, console=err_console, echo=echo)
    say(f"wrote {result.markdown}, {result.metrics} and {result.report}")


def proposal_blend(
    model: str = typer.Option(
        ..., "--model", help="A run directory of 'gptdriver train --proposal NAME', or 'embedded' (the shipped one)."
    ),
    data: Path = typer.Option(
        ..., "--data", help="The dataset the run trained on: the fit plans its train split (val is never read)."
    ),
    out: Path = typer.Option(..., "--out", help="Study directory; rerunning into it resumes the planning."),
    sample: int | None = typer.Option(
        None, "--sample", min=1, help="Fit on an even spread of N train frames (default: all of them)."
    ),
    min_frames: int = typer.Option(
        30, "--min-frames", min=1, help="A meta action gets a share of its own only with at least N frames."
    ),
    into_run: bool = typer.Option(
        True,
        "--into-run/--no-into-run",
        help="Also save the blend in the run directory, where plan, closed-loop and serve read it "
        "(never into the shipped checkpoint).",
    ),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="CPU threads for torch (default: one for the embedded model's size)."
    ),
) -> None:
    """Fit how much of its learned proposal a run blends into each plan, on its own train frames.

    The run plans the train frames with the default decoding, each prompt showing the frame's
    out-of-fold proposal (5 folds by scene, the run's seed), so it trusts the proposal as it would
    on val. Every share in tenths is then applied as plan applies it, self-reflection included, and
    the best share overall and per meta action (with at least --min-frames frames) is kept: the
    model may know when to stop better than its proposal, and how to turn worse.

    Writes OUT/proposal_blend.json, OUT/proposal_blend_study.json (each share's L2 and collision,
    the fit, and the fit on held-out scenes) and the answers (OUT/answers.jsonl, resumable); with
    --into-run, the run's own proposal_blend.json, which a later `plan --model RUN` uses unless
    --proposal-blend names one share.

    Example: gptdriver experiment proposal-blend --model runs/lm --data runs/data --sample 4000 --out runs/blend
    """
    from gptdriver.experiments.proposal_blend import fit_run_blend, study_lines
    from gptdriver.planners.lm.run import configure_torch

    configure_torch(threads)
    study = fit_run_blend(
        model, data, out, sample=sample, min_frames=min_frames, into_run=into_run, console=err_console
    )
    for line in study_lines(study):
        say(line)
