"""In-context learning against fine-tuning (the paper's Table 3).

A model is prompted with k solved train frames (prompt and target answer, as earlier chat turns)
before each val frame, and compared with a fine-tuned model prompted plainly, on the same frames.
Models: ``openai:MODEL`` (OpenAI or any compatible server via ``base_url``), ``hf:PATH``, a run
directory of ``gptdriver train`` or ``embedded``. The embedded model is small and trained from
scratch on planning answers only: it has no in-context ability, and the outputs say so.

Layout of OUT::

    experiment.json            the settings (a rerun with others is refused)
    exemplars.json             each frame's exemplar tokens, in prompt order
    icl.jsonl                  the in-context plans, appended batch by batch (a rerun skips done frames)
    finetuned-<model>.jsonl    the fine-tuned model's plans, the same way
    icl.md, icl.json           the Table 3 rows; report.md, metrics.json, l2.png, collision.png
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gptdriver.dataset import load_dataset
from gptdriver.dataset.predictions import read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import EvaluationResult, evaluate_plans
from gptdriver.evaluation.metrics import HORIZON_KEYS
from gptdriver.experiments.common import WEIGHED, check_settings, file_name, progress_counter
from gptdriver.experiments.exemplars import SELECTIONS, InContextPlanner, exemplar_pairs, select_exemplars
from gptdriver.experiments.few_shot import complete_future
from gptdriver.io import write_text_atomically
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.lm import run as run_dirs
from gptdriver.planners.lm.decoding import DEFAULT_MAX_NEW_TOKENS, DecodingConfig
from gptdriver.planners.spec import (
    EMBEDDED,
    HF_PREFIX,
    LANGUAGE_MODELS,
    OPENAI_PREFIX,
    load_spec_planner,
    parse_model_spec,
)
from gptdriver.reports.report import write_json, write_report
from gptdriver.reports.tables import markdown_table

EXPERIMENT = "icl"
MODEL_KINDS = LANGUAGE_MODELS  # --model and --finetuned: openai:MODEL, hf:PATH, a run directory, embedded
ICL_FILE = "icl.jsonl"
EMBEDDED_WARNING = (
    "the embedded model is small and trained from scratch on planning answers alone: it has no in-context "
    "ability, so its in-context numbers show a model that cannot use exemplars (and prompts longer than its "
    "context fail as invalid). Use a pretrained model (hf:PATH, openai:MODEL) to study in-context learning."
)


@dataclass(frozen=True)
class ICLConfig:
    """model: the in-context model (``openai:MODEL``, ``hf:PATH``, a run directory or ``embedded``).
    k, selection, seed: how many exemplars, chosen how (nearest or random) and the random seed.
    finetuned: the fine-tuned model to compare with (the same specs), or None.
    split, limit: the frames planned (those with a complete human future; the first ``limit``).
    base_url: an OpenAI-compatible server for ``openai:`` models.
    reasoning: ask for reasoning (None: as a local run was trained; on for OpenAI models).
    batch_size: frames per request batch (each batch is appended to the predictions at once).
    max_new_tokens: local models' free-text budget (None: the planner's default).
    """

    model: str
    k: int = 3
    selection: str = "nearest"
    seed: int = 0
    finetuned: str | None = None
    split: str = "val"
    limit: int | None = None
    base_url: str | None = None
    reasoning: bool | None = None
    batch_size: int = 8
    max_new_tokens: int | None = None
    convention: str = "uniad"
    collision: str = "grid"

    def __post_init__(self):
        if self.k < 1:
            raise GptDriverError(f"--k must be at least 1 exemplar, got {self.k}")
        if self.selection not in SELECTIONS:
            raise GptDriverError(f"--selection must be {' or '.join(SELECTIONS)}, got {self.selection!r}")
        if self.limit is not None and self.limit < 1:
            raise GptDriverError(f"--limit must be at least 1, got {self.limit}")
        if self.batch_size < 1:
            raise GptDriverError(f"--batch-size must be at least 1, got {self.batch_size}")
        if self.split == "train":
            raise GptDriverError("--split train: the exemplars come from the train split; plan val (or another split)")

    def settings(self) -> dict:
        """What the in-context plans depend on (the limit and the fine-tuned model may change)."""
        return {
            "model": self.model,
            "k": self.k,
            "selection": self.selection,
            "seed": self.seed,
            "split": self.split,
            "base_url": self.base_url,
            "reasoning": self.reasoning,
            "max_new_tokens": self.max_new_tokens,
            "convention": self.convention,
            "collision": self.collision,
            # Local models weigh their meta actions; plans made before they did refuse to mix.
            "meta_actions": None if self.model.startswith(OPENAI_PREFIX) else WEIGHED,
        }


@dataclass
class ICLResult:
    results: dict[str, EvaluationResult]
    warnings: list[str]
    markdown: Path
    metrics: Path
    report: Path


def is_embedded_spec(spec: str) -> bool:
    """Whether ``spec`` names the embedded model: ``embedded`` or a run directory trained from it
    (False for anything else, even a spec that names nothing: the planner may come ready-made)."""
    if spec == EMBEDDED:
        return True
    path = Path(spec)
    return (
        not spec.startswith((OPENAI_PREFIX, HF_PREFIX))
        and run_dirs.is_run_dir(path)
        and run_dirs.read_run_config(path).model == EMBEDDED
    )


def language_planner(spec: str, config: ICLConfig, ledger: Path | None = None):
    """A LanguageModelPlanner for any model spec this experiment takes. It plans without
    self-reflection: the study measures what the prompts make of the model."""
    decoding = DecodingConfig(
        batch_size=config.batch_size,
        max_new_tokens=config.max_new_tokens or DEFAULT_MAX_NEW_TOKENS,
        reflection=False,
    )
    return load_spec_planner(
        parse_model_spec(spec, MODEL_KINDS),
        decoding,
        reasoning=config.reasoning,
        base_url=config.base_url,
        ledger=ledger,
    )


def run_icl(
    data: str | Path,
    out: str | Path,
    config: ICLConfig,
    *,
    planner=None,
    finetuned_planner=None,
    console=None,
    echo: Callable[[str], None] | None = None,
) -> ICLResult:
    """Run (or resume) the in-context experiment. ``planner`` / ``finetuned_planner``: ready
    LanguageModelPlanners to use instead of loading ``config.model`` / ``config.finetuned``."""
    from gptdriver.planners.planning import plan_to_file

    out = Path(out)
    # A spec that cannot work fails before any file is written.
    for spec, ready in ((config.model, planner), (config.finetuned, finetuned_planner)):
        if spec is not None and ready is None:
            parse_model_spec(spec, MODEL_KINDS)
    sweep_stale_partials_in(out)
    say = echo or (lambda line: None)
    dataset = load_dataset(data)
    frames = complete_future(dataset.split(config.split))[: config.limit]
    if not frames:
        raise GptDriverError(f"{data}: split {config.split!r} has no frame with a complete human future to plan")
    pool = complete_future(dataset.split("train"))
    if not pool:
        raise GptDriverError(f"{data}: the train split has no frame with a complete human future to use as an exemplar")
    check_settings(
        out, EXPERIMENT, {"data": str(Path(data).resolve()), **config.settings()}, lambda: _has_plans(out / ICL_FILE)
    )

    if planner is None:
        planner = language_planner(config.model, config, ledger=out / "ledger-icl.jsonl")
    warnings = []
    if is_embedded_spec(config.model):
        warnings.append(f"{config.model}: {EMBEDDED_WARNING}")
        say(f"warning: {warnings[-1]}")
    chosen = select_exemplars([f.observation for f in frames], pool, config.k, config.selection, config.seed)
    write_json(out / "exemplars.json", {f.token: [pool[i].token for i in row] for f, row in zip(frames, chosen)})
    used = sorted(set(chosen.ravel().tolist()))
    pairs = dict(zip(used, exemplar_pairs([pool[i] for i in used], planner.encoder, planner.reasoning)))
    exemplars = {f.token: tuple(pairs[i] for i in row) for f, row in zip(frames, chosen)}

    icl_name = f"in-context ({config.model}, k={config.k}, {config.selection})"
    runs = [(icl_name, InContextPlanner(planner, exemplars), out / ICL_FILE)]
    if config.finetuned is not None or finetuned_planner is not None:
        suffix = "" if config.finetuned is None else f"-{file_name(config.finetuned)}"
        if finetuned_planner is None:
            finetuned_planner = language_planner(
                config.finetuned, config, ledger=out / f"ledger-finetuned{suffix}.jsonl"
            )
        name = "fine-tuned" if config.finetuned is None else f"fine-tuned ({config.finetuned})"
        runs.append((name, finetuned_planner, out / f"finetuned{suffix}.jsonl"))

    results = {}
    for name, method, path in runs:
        with progress_counter(console, f"planning: {name}", len(frames)) as advance:
            outcome = plan_to_file(
                method, frames, path, batch_size=config.batch_size, on_batch=lambda p: advance(len(p))
            )
        results[name] = evaluate_plans(
            frames, read_predictions(path), convention=config.convention, collision=config.collision
        )
        say(
            f"{name}: planned {outcome.planned} frames, {outcome.skipped} done before; "
            f"L2 avg {results[name].l2['avg']:.2f} m, "
            f"collision avg {results[name].collision['avg']:.2f} %, invalid {100 * results[name].invalid_share:.1f} %"
            + (
                f"; {len(outcome.transport_failures)} requests failed in transit (counted invalid; rerun to retry them)"
                if outcome.transport_failures
                else ""
            )
        )

    report = write_report(
        out,
        results,
        title="In-context learning against fine-tuning",
        scene_of={frame.token: frame.scene_id for frame in frames},
    ).markdown
    prompt_tokens = {name: _mean_prompt_tokens(read_predictions(path), frames) for name, _, path in runs}
    markdown, metrics = _write_table(out, results, prompt_tokens, config, len(frames), warnings)
    return ICLResult(results=results, warnings=warnings, markdown=markdown, metrics=metrics, report=report)


def _has_plans(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 0


def _mean_prompt_tokens(plans, frames: Sequence) -> float | None:
    counts = [
        plans[f.token].prompt_tokens for f in frames if f.token in plans and plans[f.token].prompt_tokens is not None
    ]
    return float(np.mean(counts)) if counts else None


def _write_table(
    out: Path, results, prompt_tokens, config: ICLConfig, n_frames: int, warnings: list[str]
) -> tuple[Path, Path]:
    def number(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    headers = ["method", *(f"L2 {k} (m)" for k in HORIZON_KEYS), *(f"Col. {k} (%)" for k in HORIZON_KEYS)]
    headers += ["invalid (%)", "prompt tokens"]
    rows = [
        [
            name,
            *(number(r.l2[k]) for k in HORIZON_KEYS),
            *(number(r.collision[k]) for k in HORIZON_KEYS),
            f"{100 * r.invalid_share:.2f}",
            "-" if prompt_tokens[name] is None else f"{prompt_tokens[name]:.0f}",
        ]
        for name, r in results.items()
    ]
    notes = [
        f"- {n_frames} frames of split {config.split!r}; each in-context prompt holds {config.k} solved train frames "
        f"chosen by {'nearest ego status' if config.selection == 'nearest' else f'random draw (seed {config.seed})'} "
        "as earlier chat turns.",
        f"- Convention **{config.convention}**, collision **{config.collision}**; invalid plans are filled by the "
        "constant-velocity fallback (see report.md for valid-only numbers and the reasons).",
    ]
    notes += [f"- **Warning:** {warning}" for warning in warnings]
    markdown = "\n\n".join(
        [
            "# In-context learning against fine-tuning (the paper's Table 3)",
            "\n".join(notes),
            markdown_table(headers, rows),
            "Charts: ![L2 by horizon](l2.png) ![Collision by horizon](collision.png)",
        ]
    )
    markdown_path = out / "icl.md"
    write_text_atomically(markdown_path, markdown + "\n")
    metrics_path = out / "icl.json"
    write_json(
        metrics_path,
        {
            "experiment": EXPERIMENT,
            "settings": config.settings(),
            "finetuned": config.finetuned,
            "frames": n_frames,
            "warnings": warnings,
            "rows": {
                name: {**result.to_dict(), "mean_prompt_tokens": prompt_tokens[name]}
                for name, result in results.items()
            },
        },
    )
    return markdown_path, metrics_path
