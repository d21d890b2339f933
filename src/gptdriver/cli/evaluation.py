"""Evaluation and reports: open-loop metrics of predictions files, comparison reports, figures of
single frames, and the demo that runs the whole chain."""

from __future__ import annotations

from pathlib import Path

import typer

from gptdriver.cli.common import (
    COLLISION_HELP,
    CONVENTION_HELP,
    INDEX,
    SAMPLE_HELP,
    SNAP_HELP,
    SPLIT_ALL,
    TOKEN,
    console,
    say,
)
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.bootstrap import DEFAULT_RESAMPLES
from gptdriver.reports.scoring import ScoredFrames, read_plans_for, score_predictions, split_frames


def _scored_frames(data: Path, split: str, sample: int | None) -> ScoredFrames:
    scored = split_frames(data, split, sample)
    if scored.left_out:
        say(
            f"scoring an even spread of {len(scored.frames)} of the {scored.split_size} frames "
            f"of split {split!r} (--sample)"
        )
    return scored


def evaluate(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the ground truth."),
    pred: Path = typer.Option(
        ..., "--pred", help="Predictions: JSON lines (.jsonl, as planners write) or GPT-Driver's .pkl."
    ),
    split: str = typer.Option("val", "--split", help="Split to evaluate ('all' for every frame)."),
    convention: str = typer.Option("uniad", "--convention", help=CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=COLLISION_HELP),
    snap_small: float = typer.Option(0.0, "--snap-small", help=SNAP_HELP),
    sample: int | None = typer.Option(None, "--sample", min=1, help=SAMPLE_HELP),
    out: Path | None = typer.Option(None, "--out", help="Write every number as JSON here (e.g. metrics.json)."),
) -> None:
    """L2 (m) and collision rate (%) at 1 s, 2 s, 3 s and avg, by mission command and meta action.

    Every frame of the split counts: a frame without a plan, or with a failed one, is invalid and is
    filled with the constant-velocity plan (v * t); numbers on valid frames only are shown beside.

    Example: gptdriver evaluate --data runs/nuscenes --pred runs/gpt-driver.jsonl --convention stp3
    --out runs/metrics.json
    """
    from gptdriver.reports.report import write_json
    from gptdriver.reports.tables import result_tables

    result = score_predictions(
        _scored_frames(data, split, sample), pred, convention=convention, collision=collision, snap_below_m=snap_small
    )
    for table in result_tables(result):
        console.print(table)
    if result.unmatched_predictions:
        say(f"note: {result.unmatched_predictions} predictions are for frames outside split {split!r}")
    if result.excluded_incomplete_future:
        say(f"note: {result.excluded_incomplete_future} frames without a complete human future were excluded")
    if result.meta_action_note:
        say(f"note: {result.meta_action_note}")
    if result.reflection_fired:
        say(
            f"self-reflection fired on {result.reflection_fired} of {result.frames} frames "
            f"({result.reflection_fired / result.frames:.1%}) and changed the plan on {result.reflection_changed} "
            f"({result.reflection_changed / result.frames:.1%}), {result.reflection_later_contact} of them to a later "
            "contact with nothing collision-free"
        )
    if out is not None:
        write_json(out, {"split": split, "sample": sample, "predictions": str(pred), **result.to_dict()})
        say(f"wrote {out}")


def report(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the ground truth."),
    pred: list[Path] = typer.Option(
        ..., "--pred", help="A predictions file per planner (.jsonl or .pkl); repeat the option."
    ),
    name: list[str] = typer.Option(
        [], "--name", help="Planner names, one per --pred in order (default: the file names)."
    ),
    split: str = typer.Option("val", "--split", help="Split to evaluate ('all' for every frame)."),
    convention: str = typer.Option("uniad", "--convention", help=CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=COLLISION_HELP),
    snap_small: float = typer.Option(0.0, "--snap-small", help=SNAP_HELP),
    sample: int | None = typer.Option(None, "--sample", min=1, help=SAMPLE_HELP),
    resamples: int = typer.Option(
        DEFAULT_RESAMPLES,
        "--resamples",
        min=1,
        help="Resamples of the bootstrap over whole scenes: each planner's 95 % interval of avg L2 and "
        "collision, and of its difference from the first --pred (paired: the same scenes drawn for all).",
    ),
    out: Path = typer.Option(..., "--out", help="Directory for report.md, l2.png, collision.png and metrics.json."),
) -> None:
    """Compare planners: a Markdown table, the spread over scenes, PNG charts per horizon and every
    number as JSON. The first --pred is the reference the others' differences are taken from.

    Example: gptdriver report --data runs/nuscenes --pred runs/cv.jsonl --pred runs/gpt.jsonl
    --name CV --name GPT --out runs/report
    """
    from gptdriver.reports.report import write_report

    if name and len(name) != len(pred):
        raise GptDriverError(f"{len(name)} --name for {len(pred)} --pred; give one name per predictions file or none")
    names = list(name) or [path.stem for path in pred]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise GptDriverError(f"planner names must differ, {', '.join(repeated)} repeats; name them with --name")
    scored = _scored_frames(data, split, sample)
    results = {
        planner: score_predictions(scored, path, convention=convention, collision=collision, snap_below_m=snap_small)
        for planner, path in zip(names, pred)
    }
    files = write_report(
        out, results, scene_of={frame.token: frame.scene_id for frame in scored.frames}, resamples=resamples
    )
    for planner, result in results.items():
        row = files.spread.get(planner)
        difference = row.l2_difference if row is not None else None
        say(
            f"{planner}: L2 avg {result.l2['avg']:.2f} m, collision avg {result.collision['avg']:.2f} %, "
            f"{result.invalid} invalid of {result.frames}"
            + (
                f"; L2 minus {names[0]}'s {difference.mean:+.2f} m (95 % over scenes "
                f"{difference.low:+.2f} .. {difference.high:+.2f})"
                if difference
                else ""
            )
        )
    say(f"wrote {files.markdown}, {files.metrics} and {len(files.charts)} charts")


def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Output directory; a rerun resumes what is there."),
    quick: bool = typer.Option(False, "--quick", help="Less data and training: about 5 minutes on 2 CPU cores."),
    from_scratch: bool = typer.Option(
        False, "--from-scratch", help="Train the embedded model from random weights, not the shipped checkpoint."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulation, the training and the baselines."),
) -> None:
    """The main job: simulate, label, fine-tune the embedded model, plan, compare with baselines, report.

    Writes DIR/report.md, DIR/metrics.json, charts and reasoning figures (DIR/figures). Every
    stage resumes: rerun the same command after an interruption.
    """
    from gptdriver.demo import preset_named, run_demo

    run_demo(out, preset_named("quick" if quick else "default", seed=seed), from_scratch=from_scratch, console=console)


def viz(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the frames."),
    pred: Path = typer.Option(..., "--pred", help="Predictions (.jsonl as planners write, or GPT-Driver's .pkl)."),
    out: Path = typer.Option(..., "--out", help="A .png for one frame, or a directory (--auto: always a directory)."),
    token: str | None = TOKEN,
    index: int | None = INDEX,
    auto: int | None = typer.Option(
        None,
        "--auto",
        help="Draw the N most telling frames: notable objects, turns, invalid outputs, collisions, largest errors.",
    ),
    split: str | None = SPLIT_ALL,
) -> None:
    """Draw frames as the paper's Fig. 4: bird's-eye view beside the model's reasoning.

    Left: the ego, the objects as boxes with their predicted futures, the human (green) and planned
    (orange) trajectories, the objects the model called notable in red. Right: the thoughts and meta
    action the model wrote.

    Example: gptdriver viz --data runs/highway --pred runs/lm-val.jsonl --auto 6 --out runs/figures
    """
    from gptdriver.dataset import load_dataset
    from gptdriver.experiments.figures import draw_auto, draw_one

    if sum(choice is not None for choice in (token, index, auto)) != 1:
        raise GptDriverError("give exactly one of --token, --index or --auto")
    dataset = load_dataset(data)
    plans = read_plans_for(pred, dataset.frames)
    if auto is None:
        path = draw_one(dataset, plans, out, token=token, index=index, split=split, source=str(pred))
        say(f"wrote {path}")
        return
    for path, pick in draw_auto(dataset, plans, out, auto, split=split, source=str(pred)):
        say(f"{pick.reason}: {pick.frame.token} -> {path}")
