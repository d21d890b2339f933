"""The main job, ``gptdriver demo``: the whole GPT-Driver pipeline on the embedded default.

Stages, each resumable (a rerun with the same ``--out`` skips or continues what is done):

1. **data**: simulate highway, merge, roundabout and intersection scenes, and merge them;
2. **language**: build the prompts and chain-of-thought labels (an export of the train split);
3. **train**: fine-tune the embedded language model (from the shipped checkpoint, unless
   ``--from-scratch``);
4. **plan**: plan the val split with it;
5. **baselines**: plan the same frames with constant velocity, constant acceleration, lane-velocity
   (the map's route centreline at the current speed), the ego MLP, the object-aware MLP and the
   context MLP (objects plus the route);
6. **report**: evaluate everything in the UniAD convention and write ``report.md``,
   ``metrics.json``, the charts and a handful of reasoning figures (with the road drawn).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from gptdriver.errors import GptDriverError
from gptdriver.io import write_text_atomically
from gptdriver.partials import sweep_stale_partials_in

ENVIRONMENTS = ("highway", "merge", "roundabout", "intersection")
LM_NAME = "gpt-driver"


@dataclass(frozen=True)
class DemoConfig:
    """How much work the demo does. ``scenes`` per environment; ``duration`` seconds per scene
    (None: the environment's default); the language model trains for at most ``train_minutes``,
    its learning-rate schedule fitted to them (``fit_to_time``), and plans each frame by weighing
    its likely meta actions, each followed by the median of ``samples`` sampled trajectories (1:
    greedy). It evaluates (val loss, and the L2 of
    a few planned val frames) ``evaluations`` times while it trains: each costs seconds that the
    quick preset's short budget would otherwise spend training."""

    name: str
    scenes: dict[str, int]
    duration: float | None
    train_minutes: float
    train_epochs: float
    max_val_frames: int | None
    figures: int = 6
    seed: int = 0
    samples: int = 4
    evaluations: int = 10


PRESETS = {
    "quick": DemoConfig(
        name="quick",
        scenes={"highway": 3, "merge": 3, "roundabout": 3, "intersection": 6},
        duration=15.0,
        train_minutes=1.5,
        train_epochs=2.0,
        max_val_frames=96,
        figures=4,
        evaluations=2,
    ),
    "default": DemoConfig(
        name="default",
        scenes={"highway": 24, "merge": 24, "roundabout": 24, "intersection": 48},
        duration=None,
        train_minutes=15.0,
        train_epochs=6.0,
        max_val_frames=640,
        figures=8,
    ),
}


@dataclass
class DemoResult:
    out: Path
    metrics: dict
    seconds: dict[str, float] = field(default_factory=dict)


def _stage(console: Console, number: int, title: str) -> None:
    console.rule(f"[bold]{number}/6 {title}")


def _progress(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    )


def _simulate(out: Path, preset: DemoConfig, console: Console) -> Path:
    from gptdriver.dataset.merge import merge_datasets
    from gptdriver.dataset.store import read_manifest
    from gptdriver.errors import DatasetError
    from gptdriver.sources.highway.config import SimulationConfig
    from gptdriver.sources.highway.simulate import simulate_dataset

    def complete(path: Path) -> bool:
        try:
            read_manifest(path)
            return True
        except DatasetError:
            return False

    mixed = out / "data" / "mixed"
    if complete(mixed):
        console.print(f"data: reusing {mixed}")
        return mixed
    parts = []
    for index, env in enumerate(ENVIRONMENTS):
        path = out / "data" / env
        if not complete(path):
            config = SimulationConfig(
                env=env, scenes=preset.scenes[env], seed=preset.seed + index, duration=preset.duration
            )
            console.print(f"simulating {preset.scenes[env]} {env} scenes")
            simulate_dataset(config, path, overwrite=path.exists())
        parts.append(path)
    merge_datasets(parts, mixed, overwrite=mixed.exists())
    return mixed


def _export_language(dataset, encoder, out: Path, console: Console) -> None:
    from gptdriver.language.chat import build_chat

    target = out / "language" / "examples.txt"
    if target.exists():
        console.print(f"language: reusing {target.parent}")
        return
    frames = [f for f in dataset.split("train") if f.truth.future_mask.all()]
    if not frames:
        raise GptDriverError(f"{dataset.path}: no train frame has a complete future")
    # A few complete examples, to read: the model is trained on the same messages.
    picks = [frames[i] for i in range(0, len(frames), max(1, len(frames) // 3))][:3]
    lines = []
    for frame in picks:
        example = build_chat(frame, encoder, reasoning=True)
        lines += [
            f"=== {frame.token} ===",
            "--- system ---",
            example.system,
            "--- user ---",
            example.user,
            "--- assistant ---",
            example.assistant,
            "",
        ]
    write_text_atomically(target, "\n".join(lines))
    console.print(f"language: {len(frames)} train examples; three of them written to {target}")


def _plan_with_progress(plan: Callable, frames, console: Console, label: str) -> None:
    """Run ``plan(on_batch=...)``, which plans ``frames`` resumably and returns its planning outcome
    (frames already planned are skipped), with a bar."""
    with _progress(console) as progress:
        task = progress.add_task(label, total=len(frames))
        outcome = plan(on_batch=lambda plans: progress.advance(task, len(plans)))
        progress.advance(task, outcome.skipped)


def _val_frames(dataset, preset: DemoConfig):
    from gptdriver.dataset import even_spread

    frames = dataset.split("val")
    if preset.max_val_frames is not None:
        frames = even_spread(frames, preset.max_val_frames)
    if not frames:
        raise GptDriverError(f"{dataset.path}: the val split is empty; simulate more scenes")
    return frames


def run_demo(
    out: str | Path,
    preset: DemoConfig,
    *,
    from_scratch: bool = False,
    console: Console | None = None,
    log: Callable[[str], None] | None = None,
) -> DemoResult:
    """Run (or resume) the demo into ``out``; returns the metrics of every planner."""
    from gptdriver.dataset import load_dataset
    from gptdriver.dataset.predictions import read_predictions
    from gptdriver.evaluation.evaluate import evaluate_plans
    from gptdriver.experiments.figures import draw_auto
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.lm.run import embedded_start
    from gptdriver.planners.lm.training import TrainingConfig, train_language_model
    from gptdriver.planners.planning import plan_to_file
    from gptdriver.planners.prompt_tools import PromptTools
    from gptdriver.planners.registry import baseline_names, fit_baseline
    from gptdriver.planners.spec import parse_model_spec
    from gptdriver.planners.split_planning import plan_split
    from gptdriver.reports.report import write_json, write_report

    console = console or Console()
    out = Path(out)
    sweep_stale_partials_in(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 1)
        clock = now

    _stage(console, 1, "simulate a mixed dataset")
    data = _simulate(out, preset, console)
    dataset = load_dataset(data)
    lap("data")

    start_from = embedded_start(from_scratch)
    config = TrainingConfig(
        model="embedded",
        epochs=preset.train_epochs,
        max_minutes=preset.train_minutes,
        fit_to_time=True,  # a schedule cut off by the time limit leaves the model worse than it started
        seed=preset.seed,
        init_from=start_from,
        evaluations=preset.evaluations,
    )

    _stage(console, 2, "prompts and chain-of-thought labels")
    prompt_config = config.resolved().prompt_config()
    # The prompts read the tools the fine-tune will (a start that plans with a proposal or a memory).
    encoder = PromptTools.of_dataset(prompt_config, dataset, seed=config.seed).encoder(prompt_config)
    _export_language(dataset, encoder, out, console)
    lap("language")

    _stage(console, 3, "fine-tune the embedded language model")
    if start_from is None and not from_scratch:
        console.print("no shipped embedded checkpoint is installed: training from scratch")
    run_dir = out / "model"
    result = train_language_model(data, run_dir, config, resume=True, console=console)
    console.print(
        "trained: "
        f"{json.dumps({k: result.metrics.get(k) for k in ('parameters', 'steps', 'epochs', 'eval_loss', 'eval_l2')})}"
    )
    lap("train")

    _stage(console, 4, "plan the val split with the language model")
    frames = _val_frames(dataset, preset)
    predictions = out / "predictions"
    decoding = DecodingConfig(samples=preset.samples, seed=preset.seed)
    # As `plan` plans: one planner per core, this process among them (see gptdriver.planners.workers).
    spec, lm_path = parse_model_spec(run_dir), predictions / f"{LM_NAME}.jsonl"
    _plan_with_progress(
        lambda on_batch: plan_split(spec, frames, lm_path, decoding, on_batch=on_batch).outcome,
        frames,
        console,
        "planning",
    )
    lap("plan")

    _stage(console, 5, "baselines")
    train_frames = dataset.split("train")
    for name in baseline_names():
        path = predictions / f"{name}.jsonl"
        baseline = fit_baseline(name, train_frames, seed=preset.seed)
        _plan_with_progress(partial(plan_to_file, baseline, frames, path, batch_size=256), frames, console, name)
    lap("baselines")

    _stage(console, 6, "evaluate and report")
    plans = {LM_NAME: read_predictions(predictions / f"{LM_NAME}.jsonl")}
    plans.update({name: read_predictions(predictions / f"{name}.jsonl") for name in baseline_names()})
    results = {
        name: evaluate_plans(frames, by_token, convention="uniad", collision="grid") for name, by_token in plans.items()
    }
    write_report(
        out,
        results,
        title=f"gptdriver demo ({preset.name}){_decoding_note(preset)}",
        scene_of={frame.token: frame.scene_id for frame in frames},
    )
    figures = draw_auto(dataset, plans[LM_NAME], out / "figures", preset.figures, split="val")
    lap("report")

    metrics = {name: r.to_dict() for name, r in results.items()}
    summary = {"preset": asdict(preset), "seconds": seconds, "training": result.metrics, "planners": metrics}
    write_json(out / "demo.json", summary)
    _summary_table(results, console)
    console.print(
        f"wrote {out / 'report.md'}, {out / 'metrics.json'}, charts, and {len(figures)} figures in {out / 'figures'}"
    )
    return DemoResult(out=out, metrics=metrics, seconds=seconds)


def _summary_table(results, console: Console) -> None:
    table = Table(title="open-loop results on the val split (UniAD convention)")
    for column in ("planner", "L2 1s", "L2 2s", "L2 3s", "L2 avg", "coll. avg %", "invalid %"):
        table.add_column(column, justify="right" if column != "planner" else "left")
    for name, result in results.items():
        l2, collision = result.l2, result.collision
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        table.add_row(
            name,
            fmt(l2["1s"]),
            fmt(l2["2s"]),
            fmt(l2["3s"]),
            fmt(l2["avg"]),
            fmt(collision["avg"]),
            f"{100 * result.invalid_share:.1f}",
        )
    console.print(table)


def preset_named(name: str, **overrides) -> DemoConfig:
    if name not in PRESETS:
        raise GptDriverError(f"unknown preset {name!r}; choose {', '.join(PRESETS)}")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})


def _decoding_note(preset: DemoConfig) -> str:
    weighing = f"; {LM_NAME} weighs its likely meta actions"
    if preset.samples == 1:
        return f"{weighing}, each followed greedily"
    return f"{weighing}, each followed by the median of {preset.samples} sampled trajectories"
