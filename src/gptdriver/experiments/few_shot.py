"""The few-shot study (the paper's Table 2): every planner trained on the same shares of the data.

For each fraction the train split's scenes are sampled once (by scene, seeded,
:func:`gptdriver.dataset.sample_scenes`), and the language-model planner and the learned baselines
all train on exactly those frames; the analytic baselines need no training and are evaluated once,
as reference rows. Every method plans the whole val split and is scored by
:func:`gptdriver.evaluation.evaluate.evaluate_plans`.

Layout of OUT (see :mod:`gptdriver.experiments.common`)::

    runs/<baseline>/reference/            analytic baselines: predictions.jsonl, result.json
    runs/<baseline>/fraction-F/           learned baselines: model/, predictions.jsonl, result.json
    runs/language-model/fraction-F/       run/ (the training run, resumable), predictions.jsonl, result.json
    few_shot.md, few_shot.json, few_shot.png   the table, every number, avg L2 and collision vs fraction

A cell's ``result.json`` is written once it is evaluated; a rerun skips it. A language-model run
stopped by ``max_minutes_per_run`` still gets a (flagged, incomplete) cell; the next rerun resumes
its training from the last checkpoint, re-plans and replaces the cell.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gptdriver import safejson
from gptdriver.dataset import Dataset, load_dataset, sample_scenes, write_dataset
from gptdriver.dataset.predictions import read_predictions, write_predictions
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.experiments.common import (
    WEIGHED,
    CellStore,
    check_settings,
    fraction_key,
    fraction_label,
    progress_counter,
)
from gptdriver.frames.types import Frame
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.lm.decoding import DEFAULT_MAX_NEW_TOKENS, DecodingConfig
from gptdriver.planners.lm.training import TrainingConfig
from gptdriver.planners.registry import baseline_names, fit_baseline, planner_spec

EXPERIMENT = "few-shot"
LANGUAGE_MODEL = "language-model"
REFERENCE = "reference"
PREDICTIONS_FILE = "predictions.jsonl"


@dataclass(frozen=True)
class FewShotConfig:
    """fractions: shares of the train scenes, each in (0, 1].
    seed: the scene samples, the baselines' and the language model's training.
    baselines: registered baselines to include (None: all; analytic ones become reference rows).
    language_model: how to train the language-model planner (None: baselines only); its
        ``fraction``, ``seed`` and ``max_minutes`` are set by the experiment. The default plans no
        validation frames while training (``eval_frames=0``): the whole val split is planned after.
    max_minutes_per_run: a wall-clock limit for each language-model training (None: none).
    fit_to_time: fit each training's learning-rate schedule to that limit, so every cell ends
        annealed at its deadline instead of stopping mid-schedule (``train --fit-to-time``).
    mlp_epochs: most epochs of the learned baselines (None: their default, with early stopping).
    convention, collision: how plans are scored (see ``gptdriver evaluate --help``).
    plan_batch_size, max_new_tokens: language-model planning (None: the planner's budget).
    samples, temperature: the language model plans with the median of this many sampled
        trajectories (``plan --samples``); 1 decodes greedily, as the paper.
    """

    fractions: tuple[float, ...] = (0.01, 0.1, 0.5, 1.0)
    seed: int = 0
    baselines: tuple[str, ...] | None = None
    language_model: TrainingConfig | None = field(default_factory=lambda: TrainingConfig(eval_frames=0))
    max_minutes_per_run: float | None = None
    fit_to_time: bool = False
    mlp_epochs: int | None = None
    convention: str = "uniad"
    collision: str = "grid"
    plan_batch_size: int = 32
    max_new_tokens: int | None = None
    samples: int = 1
    temperature: float = DecodingConfig.temperature

    def __post_init__(self):
        if not self.fractions:
            raise GptDriverError("the few-shot study needs at least one fraction")
        for fraction in self.fractions:
            if not 0.0 < fraction <= 1.0:
                raise GptDriverError(f"fraction {fraction:g} is not in (0, 1]")
        for name in self.baseline_list():
            if not planner_spec(name).baseline:
                raise GptDriverError(f"{name!r} is not a baseline; baselines: {', '.join(baseline_names())}")
        if self.max_minutes_per_run is not None and not self.max_minutes_per_run > 0:
            raise GptDriverError(f"--max-minutes-per-run must be positive, got {self.max_minutes_per_run}")
        if self.fit_to_time and self.max_minutes_per_run is None:
            raise GptDriverError("--fit-to-time fits each training to --max-minutes-per-run; give it too")
        if self.mlp_epochs is not None and self.mlp_epochs < 1:
            raise GptDriverError(f"--mlp-epochs must be at least 1, got {self.mlp_epochs}")
        if self.plan_batch_size < 1:
            raise GptDriverError(f"the planning batch size must be at least 1, got {self.plan_batch_size}")
        self.decoding()  # checks samples and temperature

    def baseline_list(self) -> list[str]:
        return list(baseline_names() if self.baselines is None else self.baselines)

    def decoding(self) -> DecodingConfig:
        """How the language model decodes when it plans val (its samples seeded with the study's seed),
        without self-reflection: the study measures what the training data makes of the model."""
        return DecodingConfig(
            batch_size=self.plan_batch_size,
            max_new_tokens=self.max_new_tokens or DEFAULT_MAX_NEW_TOKENS,
            samples=self.samples,
            temperature=self.temperature,
            seed=self.seed,
            reflection=False,
        )

    def training_config(self) -> TrainingConfig | None:
        """The language model's training settings for one fraction's subset dataset (used whole)."""
        if self.language_model is None:
            return None
        return replace(
            self.language_model,
            fraction=1.0,
            seed=self.seed,
            max_minutes=self.max_minutes_per_run,
            fit_to_time=self.fit_to_time,
        )

    def settings(self) -> dict:
        """What the numbers depend on: a rerun with other values would mix incomparable cells."""
        training = None
        if self.language_model is not None:
            training = {
                k: v
                for k, v in self.training_config().to_dict().items()
                if k != "max_minutes" and not (k in _LATER_TRAINING_OPTIONS and v == _LATER_TRAINING_OPTIONS[k])
            }
        return {
            "seed": self.seed,
            "convention": self.convention,
            "collision": self.collision,
            "language_model": training,
            "mlp_epochs": self.mlp_epochs,
            "max_new_tokens": self.max_new_tokens,
            # Local planners weigh the meta actions of answers with reasoning; a study planned before
            # they did (greedy meta action, no key) refuses to mix its cells with new ones.
            **({"meta_actions": WEIGHED} if training is not None and training["reasoning"] else {}),
            # Greedy decoding records nothing, so a study made before sampling existed still resumes.
            **({"samples": self.samples, "temperature": self.temperature} if self.samples > 1 else {}),
        }


# Training options added after studies were first recorded, with the value they had before: left
# out of the settings at that value, so a study made before the option existed still resumes.
_LATER_TRAINING_OPTIONS = {"fit_to_time": False, "number_loss_weight": 0.0}


@dataclass
class FewShotResult:
    """The cells of this run's fractions and methods (records as stored), and the files written."""

    cells: list[dict]
    computed: int
    reused: int
    markdown: Path
    metrics: Path
    chart: Path


def language_model_label(config: TrainingConfig, samples: int = 1) -> str:
    decoding = f", median of {samples} samples" if samples > 1 else ""
    return f"GPT-Driver ({config.model}{decoding})"


def complete_future(frames: Sequence[Frame]) -> list[Frame]:
    """The frames evaluation scores: those with all 6 human future steps."""
    return [frame for frame in frames if np.all(frame.truth.future_mask)]


def run_few_shot(
    data: str | Path,
    out: str | Path,
    config: FewShotConfig,
    *,
    console=None,
    echo: Callable[[str], None] | None = None,
) -> FewShotResult:
    """Run (or resume) the few-shot study of ``data`` into ``out``; returns its cells and files.

    console: a rich Console for progress bars (None: none); echo: one line per finished cell.
    """
    from gptdriver.experiments.few_shot_report import write_few_shot_report

    out = Path(out)
    sweep_stale_partials_in(out)
    say = echo or (lambda line: None)
    dataset = load_dataset(data)
    train, val = dataset.split("train"), dataset.split("val")
    if not train:
        raise GptDriverError(f"{data}: the train split has no frames; the few-shot study trains on it")
    if not complete_future(val):
        raise GptDriverError(f"{data}: no val frame has a complete 6-step human future; there is nothing to score")
    store = CellStore(out)
    check_settings(out, EXPERIMENT, {"data": str(Path(data).resolve()), **config.settings()}, store.any_results)
    train_scenes = sorted({frame.scene_id for frame in train})
    subsets = {f: set(sample_scenes(train_scenes, f, seed=config.seed)) for f in config.fractions}

    names = config.baseline_list()
    analytic = [name for name in names if not planner_spec(name).trainable]
    learned = [name for name in names if planner_spec(name).trainable]
    training = config.training_config()
    jobs: list[tuple[str, float | None]] = [(name, None) for name in analytic]
    for fraction in config.fractions:
        jobs += [(name, fraction) for name in learned]
        if training is not None:
            jobs.append((LANGUAGE_MODEL, fraction))

    cells, computed = [], 0
    for number, (method, fraction) in enumerate(jobs, 1):
        key = (method, REFERENCE if fraction is None else fraction_key(fraction))
        record = store.load(*key)
        where = f"[{number}/{len(jobs)}] {method}" + ("" if fraction is None else f" at {fraction_label(fraction)}")
        if record is not None and record.get("complete", True):
            cells.append(record)
            say(f"{where}: done before, {_summary(record)}")
            continue
        frames = [] if fraction is None else [f for f in train if f.scene_id in subsets[fraction]]
        cell_dir = store.directory(*key)
        if method == LANGUAGE_MODEL:
            record = _language_model_cell(dataset, data, frames, val, cell_dir, training, config, fraction, console)
        else:
            record = _baseline_cell(method, frames, val, cell_dir, config, console)
        record.update(fraction=fraction, train_scenes=len({f.scene_id for f in frames}), train_frames=len(frames))
        for name in ("predictions", "run"):  # relative to OUT, so the directory can move
            if name in record:
                record[name] = str(Path(record[name]).relative_to(out))
        store.save(record, *key)
        cells.append(record)
        computed += 1
        say(f"{where}: {_summary(record)}" + ("" if record["complete"] else f" ({record['note']})"))

    files = write_few_shot_report(
        out, cells, config, train_scenes=len(train_scenes), subsets=subsets, val_frames=len(complete_future(val))
    )
    return FewShotResult(
        cells=cells,
        computed=computed,
        reused=len(cells) - computed,
        markdown=files[0],
        metrics=files[1],
        chart=files[2],
    )


def _summary(record: dict) -> str:
    metrics = record["metrics"]
    return (
        f"L2 avg {metrics['l2']['avg']:.2f} m, collision avg {metrics['collision']['avg']:.2f} %, "
        f"invalid {100 * metrics['invalid_share']:.1f} %"
    )


def _evaluated(val: Sequence[Frame], plans, config: FewShotConfig) -> dict:
    return evaluate_plans(val, plans, convention=config.convention, collision=config.collision).to_dict()


def _baseline_cell(name: str, frames, val, cell_dir: Path, config: FewShotConfig, console) -> dict:
    """Train (where it learns) one baseline on ``frames``, plan val, evaluate."""
    started = time.perf_counter()
    planner = fit_baseline(name, frames, seed=config.seed, max_epochs=config.mlp_epochs, progress=console is not None)
    trained = time.perf_counter()
    summary = getattr(planner, "training", None)
    if summary is not None:
        planner.save_pretrained(cell_dir / "model")
    plans = planner.plan(planner.observations(val))
    write_predictions(cell_dir / PREDICTIONS_FILE, plans)
    metrics = _evaluated(val, {plan.token: plan for plan in plans}, config)
    return {
        "method": name,
        "label": name,
        "kind": "learned" if planner_spec(name).trainable else "analytic",
        "complete": True,
        "note": None,
        "training": summary.model_dump() if summary is not None else None,
        "seconds": {"train": trained - started, "plan": time.perf_counter() - trained},
        "predictions": str(cell_dir / PREDICTIONS_FILE),
        "metrics": metrics,
    }


@contextlib.contextmanager
def subset_dataset(
    dataset: Dataset, data: str | Path, train_frames: Sequence[Frame], fraction: float, out: Path
) -> Iterator[Path]:
    """A dataset whose train split is ``train_frames`` (its val split unchanged), for trainers that
    read a dataset directory: the original for the whole train split, else a temporary copy."""
    if fraction == 1.0:
        yield Path(data)
        return
    scenes = sorted({frame.scene_id for frame in train_frames})
    val_scenes = list(dataset.splits.get("val", []))
    with tempfile.TemporaryDirectory(prefix=".subset-", dir=out) as scratch:
        yield write_dataset(
            Path(scratch) / "data",
            [*train_frames, *dataset.split("val")],
            source=dataset.manifest.get("source", "subset"),
            seed=dataset.manifest.get("seed"),
            splits={"train": scenes, "val": val_scenes},
            extra={"subset_of": str(Path(data).resolve()), "fraction": fraction},
        )


def _language_model_cell(
    dataset, data, frames, val, cell_dir: Path, training: TrainingConfig, config, fraction, console
) -> dict:
    """Train (or resume) the language model on ``frames``, plan val resumably, evaluate."""
    from gptdriver.planners.lm import run as runs
    from gptdriver.planners.lm.training import train_language_model
    from gptdriver.planners.planning import plan_to_file
    from gptdriver.planners.spec import load_language_planner

    run_dir = cell_dir / "run"
    predictions = cell_dir / PREDICTIONS_FILE
    started = time.perf_counter()
    trained_now, resumed_from = False, None
    if not (runs.is_run_dir(run_dir) and runs.read_run_config(run_dir).status == "done"):
        with subset_dataset(dataset, data, frames, fraction, cell_dir.parent) as subset:
            resumed_from = train_language_model(subset, run_dir, training, resume=True, console=console).resumed_from
        trained_now = True
        predictions.unlink(missing_ok=True)  # planned by an earlier (time-limited) state of the model
    trained = time.perf_counter()
    status = runs.read_run_config(run_dir).status
    planner = load_language_planner(run_dir, config.decoding())
    to_plan = complete_future(val)  # evaluation scores only these; planning the rest would be wasted
    with progress_counter(console, f"planning val ({fraction_label(fraction)})", len(to_plan)) as advance:
        plan_to_file(
            planner, to_plan, predictions, batch_size=config.plan_batch_size, on_batch=lambda plans: advance(len(plans))
        )
    metrics = _evaluated(val, read_predictions(predictions), config)
    training_metrics = safejson.read(run_dir / runs.METRICS_FILE, "training metrics file")
    complete = status == "done"
    return {
        "method": LANGUAGE_MODEL,
        "label": language_model_label(training, config.samples),
        "kind": LANGUAGE_MODEL,
        "complete": complete,
        "note": None if complete else "training stopped at the time limit; rerun to continue it",
        "training": {**training_metrics, "trained_in_this_run": trained_now, "resumed_from": resumed_from},
        "seconds": {"train": trained - started, "plan": time.perf_counter() - trained},
        "predictions": str(predictions),
        "run": str(run_dir),
        "metrics": metrics,
    }
