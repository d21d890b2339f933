"""The ``gptdriver`` command line. Thin on purpose: parse arguments, call the library, print.

Errors the user can fix (:class:`~gptdriver.errors.GptDriverError`) print as one line and exit 1;
usage errors exit 2, as click does.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape

from gptdriver.errors import GptDriverError, GptDriverWarning

try:  # typer >= 0.29 raises the usage errors of the click copy it bundles, not click's own.
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer uses click itself
    from click import ClickException

app = typer.Typer(
    name="gptdriver",
    help="GPT-Driver: plan driving trajectories with a language model. "
    "Data flows sources -> frames -> language -> planners -> evaluation -> reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
import_app = typer.Typer(help="Import recorded driving data into a gptdriver dataset.", no_args_is_help=True)
app.add_typer(import_app, name="import")
experiment_app = typer.Typer(help="The paper's experiments: few-shot study, in-context learning.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")
console = Console()
err_console = Console(stderr=True)


def _warn(text: str) -> None:
    """A warning line in the CLI's style (on stderr, as errors are)."""
    err_console.print(f"[yellow]warning:[/yellow] {escape(text)}", highlight=False, soft_wrap=True)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (also the console script's entry point).

    gptdriver's own warnings (:class:`~gptdriver.errors.GptDriverWarning`) print as one
    ``warning:`` line each, every time; other libraries' warnings as Python shows them."""
    with warnings.catch_warnings():
        shown_by_python = warnings.showwarning

        def show(message, category, *where) -> None:
            if issubclass(category, GptDriverWarning):
                _warn(str(message))
            else:
                shown_by_python(message, category, *where)

        warnings.simplefilter("always", GptDriverWarning)
        warnings.showwarning = show
        return _run(argv)


def _run(argv: list[str] | None) -> int:
    try:
        app(args=argv, prog_name="gptdriver", standalone_mode=False)
    except typer.Exit as exc:
        return exc.exit_code
    except ClickException as exc:
        exc.show()
        return exc.exit_code
    except typer.Abort:
        err_console.print("aborted")
        return 130
    except GptDriverError as exc:
        # escape: messages may hold brackets (e.g. gptdriver[nuscenes]) that rich would take for markup.
        err_console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


def entry_point() -> None:
    sys.exit(main())


# ---------------------------------------------------------------------------------------------
# Data: sources -> frames -> dataset
# ---------------------------------------------------------------------------------------------


@app.command()
def info(
    data: Path = typer.Argument(..., help="A dataset directory (made by simulate or import)."),
    as_json: bool = typer.Option(False, "--json", help="Print the counts as JSON instead of tables."),
) -> None:
    """Counts of a dataset: frames, scenes, splits, commands, categories, meta actions, neighbours."""
    from gptdriver.reports.dataset_info import dataset_info, render_info

    summary = dataset_info(data)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        render_info(summary, console)


# ---------------------------------------------------------------------------------------------
# Simulate: highway-env scenes with a human-like (IDM/MOBIL) ego -> the offline default dataset
# ---------------------------------------------------------------------------------------------


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", help="Dataset directory to write (atomically)."),
    env: str = typer.Option("highway", "--env", help="highway, merge, roundabout or intersection."),
    scenes: int = typer.Option(10, "--scenes", help="Scenes to simulate; each gives up to 2 x duration - 9 frames."),
    seed: int = typer.Option(0, "--seed", help="Run seed; scene i is seeded from (seed, i) alone."),
    lanes: int | None = typer.Option(None, "--lanes", help="Main-road lanes (highway 4, merge 3, roundabout 2)."),
    vehicles: int | None = typer.Option(
        None, "--vehicles", help="Traffic vehicles at the start (highway 50, merge 30, roundabout 20, intersection 15)."
    ),
    density: float | None = typer.Option(
        None, "--density", help="highway-env vehicles_density (highway, default 1.5) or spawn-rate multiplier (intersection, 1.0)."
    ),
    duration: float | None = typer.Option(
        None, "--duration", help="Seconds per scene (highway 40, others 20); scenes end early when the ego leaves the map."
    ),
    simulation_frequency: int = typer.Option(10, "--simulation-frequency", help="Physics rate in Hz, a multiple of 2."),
    prediction: str = typer.Option(
        "constant-velocity", "--prediction", help="Objects' predicted futures: constant-velocity or noisy-gt."
    ),
    prediction_noise: float = typer.Option(0.3, "--prediction-noise", help="noisy-gt: position error, m per s of horizon."),
    miss_rate: float = typer.Option(0.05, "--miss-rate", help="noisy-gt: share of objects with no prediction."),
    val_fraction: float = typer.Option(0.2, "--val-fraction", help="Share of scenes in the val split."),
    workers: int | None = typer.Option(None, "--workers", help="Parallel processes (default min(2, CPUs))."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
) -> None:
    """Simulate highway-env traffic, headless, and write every 0.5 s sample as a Frame.

    An IDM/MOBIL driver replaces the controlled vehicle, so the ego drives like a person: it keeps
    its distance, changes lanes, yields, and turns left, right or goes straight at the intersection
    (roundabout: takes the first, second or third exit), as chosen per scene. Each sample with 2 s
    of history and 3 s of future becomes a Frame; frames where the ego crashed are kept and marked.

    Example: gptdriver simulate --env intersection --scenes 50 --seed 1 --out data/intersection
    """
    from gptdriver.sources.highway.config import SimulationConfig
    from gptdriver.sources.highway.simulate import simulate_dataset

    config = SimulationConfig(
        env=env,
        scenes=scenes,
        seed=seed,
        lanes=lanes,
        vehicles_count=vehicles,
        vehicles_density=density,
        duration=duration,
        simulation_frequency=simulation_frequency,
        prediction=prediction,
        prediction_noise=prediction_noise,
        prediction_miss_rate=miss_rate,
    )
    summary = simulate_dataset(config, out, workers=workers, val_fraction=val_fraction, overwrite=overwrite)
    routes = ", ".join(f"{name} {count}" for name, count in summary["routes"].items())
    console.print(
        f"wrote {summary['frames']} frames from {summary['scenes']} {env} scenes to {out}; "
        f"ego crashed in {summary['scenes_with_ego_crash']} scenes, {summary['ego_lane_changes']} ego lane changes"
        + (f"; routes: {routes}" if routes else ""),
        highlight=False,
        soft_wrap=True,
    )


@app.command()
def kinematics(
    out: Path = typer.Option(..., "--out", help="Dataset directory to write (atomically)."),
    frames: int = typer.Option(5000, "--frames", help="Frames to write; each is its own scene."),
    seed: int = typer.Option(0, "--seed", help="The same seed writes the same frames."),
    max_speed: float = typer.Option(35.0, "--max-speed", help="Speeds are drawn uniformly in [0, this] m/s."),
    min_acceleration: float = typer.Option(-5.0, "--min-acceleration", help="Hardest braking drawn, m/s^2."),
    max_acceleration: float = typer.Option(3.0, "--max-acceleration", help="Hardest acceleration drawn, m/s^2."),
    max_yaw_rate: float = typer.Option(
        0.5, "--max-yaw-rate", help="Largest |yaw rate| drawn, rad/s; capped so lateral acceleration stays under 4 m/s^2."
    ),
    straight_fraction: float = typer.Option(0.5, "--straight-fraction", help="Share of frames with yaw rate 0."),
    val_fraction: float = typer.Option(0.05, "--val-fraction", help="Share of frames in the val split."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
) -> None:
    """Write synthetic kinematics frames for numeracy pretraining: an ego alone on an empty road.

    Each ego keeps a constant acceleration and yaw rate from 2 s before the frame to 3 s after it,
    so its future follows exactly from the ego state in the prompt: the frames teach the model the
    arithmetic of a rollout and nothing else. Merge them into a corpus and train on both:

    gptdriver kinematics --frames 5000 --out data/kinematics
    gptdriver merge data/highway data/kinematics --out data/mixed
    """
    from gptdriver.sources.synthetic_kinematics import KinematicsConfig, write_kinematics_dataset

    config = KinematicsConfig.from_options(
        frames=frames,
        seed=seed,
        max_speed=max_speed,
        min_acceleration=min_acceleration,
        max_acceleration=max_acceleration,
        max_yaw_rate=max_yaw_rate,
        straight_fraction=straight_fraction,
        val_fraction=val_fraction,
    )
    write_kinematics_dataset(config, out, overwrite=overwrite)
    console.print(f"wrote {frames} kinematics frames to {out}", highlight=False)


# ---------------------------------------------------------------------------------------------
# Import: recorded driving (NGSIM through CommonRoad)
# ---------------------------------------------------------------------------------------------


@import_app.command("commonroad")
def import_commonroad_command(
    paths: list[Path] = typer.Argument(
        ..., help="CommonRoad scenario files (.xml or .xml.gz) or directories holding them, e.g. shared/data/ngsim/us101."
    ),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    radius: float = typer.Option(50.0, "--radius", help="Other vehicles within this many metres become the ego's objects."),
    min_speed: float = typer.Option(0.0, "--min-speed", help="Skip egos slower than this (m/s), e.g. 1 to drop standstills."),
    prediction: str = typer.Option(
        "noisy-gt", "--prediction", help="Objects' predicted futures: noisy-gt (recorded future plus error) or constant-velocity."
    ),
    prediction_noise: float = typer.Option(0.3, "--prediction-noise", help="noisy-gt position error, metres per second of horizon."),
    prediction_miss_rate: float = typer.Option(0.05, "--prediction-miss-rate", help="noisy-gt share of objects without a prediction."),
    seed: int = typer.Option(0, "--seed", help="Seed for the predictions and the split."),
    val_fraction: float = typer.Option(0.2, "--val-fraction", help="Most share of frames in val (whole recording groups go there)."),
    workers: int = typer.Option(2, "--workers", help="Processes reading files (1: read in this process)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """Recorded traffic as frames: every recorded vehicle with 2 s of history and 3 s of future is an ego.

    Frames are taken every 0.5 s; the other vehicles within --radius are its objects, their recorded
    futures the ground truth. Files of one map number (USA_US101-10_1, -10_3, ...) hold the same traffic and
    crops of different maps share vehicles: each vehicle's moments are kept once. Maps that share
    vehicles go to the same split. *_S-1.xml files hold no trajectories and give no frames.

    Example: gptdriver import commonroad ../shared/data/ngsim/us101 --out runs/ngsim
    """
    from gptdriver.sources.commonroad import CommonRoadImportConfig, import_commonroad

    config = CommonRoadImportConfig(
        radius_m=radius,
        min_speed=min_speed,
        prediction=prediction,
        prediction_noise=prediction_noise,
        prediction_miss_rate=prediction_miss_rate,
        seed=seed,
        val_fraction=val_fraction,
        workers=workers,
    )
    stats = import_commonroad(paths, out, config, overwrite=overwrite, progress=True).stats
    if stats["files_without_trajectories"]:
        names = ", ".join(stats["files_without_trajectories"])
        console.print(f"no trajectories (no frames) in {len(stats['files_without_trajectories'])} files: {names}", highlight=False, markup=False)
    objects = stats["objects_per_frame"]
    console.print(
        f"{stats['files']} files, {stats['tracks']} tracks of {stats['distinct_vehicles']} distinct vehicles; "
        f"{stats['candidate_frames']} candidate frames, {stats['duplicate_frames_removed']} repeated traffic removed, "
        f"{stats['slower_than_min_speed']} slower than --min-speed",
        highlight=False,
        markup=False,
    )
    console.print(
        f"wrote {stats['frames']} frames to {out} (val {stats['val_frames']}, {len(stats['val_groups'])} of "
        f"{stats['recording_groups']} recording groups); objects per frame: mean {objects['mean']}, "
        f"max {objects['max']}; {stats['seconds']} s",
        highlight=False,
        markup=False,
    )


# ---------------------------------------------------------------------------------------------
# Import: nuScenes through nuscenes-devkit (the optional [nuscenes] extra)
# ---------------------------------------------------------------------------------------------


@import_app.command("nuscenes")
def import_nuscenes_command(
    dataroot: Path = typer.Option(..., "--dataroot", help="The nuScenes folder: holds VERSION/ (the tables) and maps/."),
    version: str = typer.Option("v1.0-mini", "--version", help="v1.0-mini, v1.0-trainval or v1.0-test."),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    cache_out: Path | None = typer.Option(
        None, "--cache-out", help="Also write GPT-Driver's cached_nuscenes_info.pkl and split.json here."
    ),
    can_bus: Path | None = typer.Option(
        None, "--can-bus", help="Folder holding the CAN bus expansion's can_bus/ (default: --dataroot); optional."
    ),
    prediction: str = typer.Option(
        "noisy-gt", "--prediction", help="Objects' predicted futures: noisy-gt (annotated future plus error) or constant-velocity."
    ),
    prediction_noise: float = typer.Option(0.3, "--prediction-noise", help="noisy-gt position error, metres per second of horizon."),
    prediction_miss_rate: float = typer.Option(0.05, "--prediction-miss-rate", help="noisy-gt share of objects without a prediction."),
    seed: int = typer.Option(0, "--seed", help="Seed for the predictions."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """nuScenes key frames as frames, in the current LIDAR_TOP frame (x right, y forward), as VAD converts them.

    Every sample of the official split scenes becomes a frame (train/val; mini_train/mini_val for
    v1.0-mini); frames near a scene's end have a partly masked future. Needs the [nuscenes] extra:
    pip install 'gptdriver[nuscenes]' (nuscenes-devkit pins numpy<2).

    Example: gptdriver import nuscenes --dataroot data/nuscenes --version v1.0-mini --out runs/nuscenes-mini
    """
    from gptdriver.sources.nuscenes import NuScenesImportConfig, import_nuscenes

    config = NuScenesImportConfig(
        dataroot=dataroot,
        version=version,
        can_bus_root=can_bus,
        prediction=prediction,
        prediction_noise=prediction_noise,
        prediction_miss_rate=prediction_miss_rate,
        seed=seed,
    )
    stats = import_nuscenes(config, out, cache_out=cache_out, overwrite=overwrite, progress=True).stats
    if stats["scenes_outside_splits"]:
        console.print(f"skipped {len(stats['scenes_outside_splits'])} scenes outside the official splits", highlight=False, markup=False)
    console.print(
        f"wrote {stats['frames']} frames of {stats['scenes']} scenes to {out} "
        f"({stats['frames_with_full_future']} with all 6 future steps, {stats['frames_with_can_bus']} with CAN bus data); "
        f"objects per frame: mean {stats['objects_per_frame']['mean']}; {stats['seconds']} s",
        highlight=False,
        markup=False,
    )
    if cache_out is not None:
        console.print(f"wrote GPT-Driver's cache to {cache_out}", highlight=False, markup=False)


# ---------------------------------------------------------------------------------------------
# Import: GPT-Driver's cached nuScenes frames; evaluation and reports (open-loop metrics)
# ---------------------------------------------------------------------------------------------


def _say(text: str) -> None:
    """Plain text out: paths and names may hold brackets that rich would take for markup."""
    console.print(text, highlight=False, markup=False, soft_wrap=True)


@import_app.command("gptdriver-cache")
def import_gptdriver_cache_command(
    pkl: Path = typer.Option(..., "--pkl", help="GPT-Driver's cached_nuscenes_info.pkl: {sample token: dict of arrays}."),
    split: Path = typer.Option(..., "--split", help='GPT-Driver\'s split.json: {"train": [tokens], "val": [tokens]}.'),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    scene_map: Path | None = typer.Option(
        None, "--scene-map", help="JSON {token: scene name} to group frames by scene (default: each token is its own scene)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """GPT-Driver's cache as a dataset, keeping split.json's splits; only tokens split.json names are imported.

    Box sizes and VAD's stored yaw are converted to gptdriver's frame; the cache has no future yaw, so
    future boxes keep their heading. Category names (vehicle.car, human.pedestrian.adult, ...) decide
    which objects the collision metrics count.

    Example: gptdriver import gptdriver-cache --pkl data/cached_nuscenes_info.pkl --split data/split.json --out runs/nuscenes
    """
    from gptdriver.sources.gptdriver_cache.importer import import_gptdriver_cache

    summary = import_gptdriver_cache(pkl, split, out, scene_map=scene_map, overwrite=overwrite, progress=True)
    splits = ", ".join(f"{name} {count}" for name, count in summary.split_frames.items())
    _say(f"wrote {summary.frames} frames ({splits}) in {summary.scenes} scenes to {summary.path}")
    for note in summary.notes:
        _say(f"note: {note}")


_CONVENTION_HELP = (
    "uniad: the value at step 2k, vehicles only (GPT-Driver's main table); stp3: the mean over steps "
    "1..2k, vehicles and pedestrians (ST-P3/VAD); any: as stp3, but a frame collides if any step up to 2k "
    "does (BEV-Planner)."
)
_COLLISION_HELP = "grid: the 0.5 m BEV occupancy grid, cell-exact to VAD (what papers publish); exact: box-box overlap."
_SNAP_HELP = (
    "Zero planned coordinates below this many metres before scoring, as AD-MLP does (0.01) against "
    "near-stopped egos flickering on the grid; 0 (default) is VAD's reference."
)


def _load_plans(pred: Path, frames) -> dict:
    """Predictions by suffix (a torn last line, from an interrupted writer, is a warning), with a
    warning when none of them is for one of ``frames``: then every frame counts invalid."""
    from gptdriver.dataset.predictions import read_any_predictions

    plans = read_any_predictions(pred)
    scored = {frame.token for frame in frames}
    if not plans:
        _warn(f"{pred}: holds no plans; all {len(scored)} frames count as invalid (missing)")
    elif scored.isdisjoint(plans):
        _warn(f"{pred}: none of its {len(plans)} plans is for one of the {len(scored)} frames; they all count as invalid (missing)")
    return plans


_SAMPLE_HELP = (
    "Score only an even spread of N frames of the split (every scene kind represented; the same N frames "
    "as plan --sample N)."
)


@dataclass(frozen=True)
class _ScoredFrames:
    """The frames scored, and the split's frames left out by --sample (their plans are not 'outside the split')."""

    frames: list
    left_out: frozenset = frozenset()


def _split_frames(data: Path, split: str, sample: int | None = None) -> _ScoredFrames:
    from gptdriver.dataset import even_spread, load_dataset

    frames = load_dataset(data).split(split)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to evaluate")
    if sample is None or sample >= len(frames):
        return _ScoredFrames(frames)
    chosen = even_spread(frames, sample)
    _say(f"scoring an even spread of {len(chosen)} of the {len(frames)} frames of split {split!r} (--sample)")
    kept = {frame.token for frame in chosen}
    return _ScoredFrames(chosen, frozenset(frame.token for frame in frames if frame.token not in kept))


def _evaluated(scored: _ScoredFrames, pred: Path, convention: str, collision: str, snap_small: float):
    from gptdriver.evaluation.evaluate import evaluate_plans

    plans = {token: plan for token, plan in _load_plans(pred, scored.frames).items() if token not in scored.left_out}
    result = evaluate_plans(scored.frames, plans, convention=convention, collision=collision, snap_below_m=snap_small)
    if result.frames == 0:
        raise GptDriverError("no frame of the split has a complete 6-step human future; there is nothing to score")
    return result


@app.command()
def evaluate(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the ground truth."),
    pred: Path = typer.Option(..., "--pred", help="Predictions: JSON lines (.jsonl, as planners write) or GPT-Driver's .pkl."),
    split: str = typer.Option("val", "--split", help="Split to evaluate ('all' for every frame)."),
    convention: str = typer.Option("uniad", "--convention", help=_CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=_COLLISION_HELP),
    snap_small: float = typer.Option(0.0, "--snap-small", help=_SNAP_HELP),
    sample: int | None = typer.Option(None, "--sample", min=1, help=_SAMPLE_HELP),
    out: Path | None = typer.Option(None, "--out", help="Write every number as JSON here (e.g. metrics.json)."),
) -> None:
    """L2 (m) and collision rate (%) at 1 s, 2 s, 3 s and avg, by mission command and meta action.

    Every frame of the split counts: a frame without a plan, or with a failed one, is invalid and is
    filled with the constant-velocity plan (v * t); numbers on valid frames only are shown beside.

    Example: gptdriver evaluate --data runs/nuscenes --pred runs/gpt-driver.jsonl --convention stp3 --out runs/metrics.json
    """
    from gptdriver.reports.report import write_json
    from gptdriver.reports.tables import result_tables

    result = _evaluated(_split_frames(data, split, sample), pred, convention, collision, snap_small)
    for table in result_tables(result):
        console.print(table)
    if result.unmatched_predictions:
        _say(f"note: {result.unmatched_predictions} predictions are for frames outside split {split!r}")
    if result.excluded_incomplete_future:
        _say(f"note: {result.excluded_incomplete_future} frames without a complete human future were excluded")
    if result.meta_action_note:
        _say(f"note: {result.meta_action_note}")
    if out is not None:
        write_json(out, {"split": split, "sample": sample, "predictions": str(pred), **result.to_dict()})
        _say(f"wrote {out}")


@app.command()
def report(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the ground truth."),
    pred: list[Path] = typer.Option(..., "--pred", help="A predictions file per planner (.jsonl or .pkl); repeat the option."),
    name: list[str] = typer.Option([], "--name", help="Planner names, one per --pred in order (default: the file names)."),
    split: str = typer.Option("val", "--split", help="Split to evaluate ('all' for every frame)."),
    convention: str = typer.Option("uniad", "--convention", help=_CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=_COLLISION_HELP),
    snap_small: float = typer.Option(0.0, "--snap-small", help=_SNAP_HELP),
    sample: int | None = typer.Option(None, "--sample", min=1, help=_SAMPLE_HELP),
    out: Path = typer.Option(..., "--out", help="Directory for report.md, l2.png, collision.png and metrics.json."),
) -> None:
    """Compare planners: a Markdown table, PNG charts per horizon and every number as JSON.

    Example: gptdriver report --data runs/nuscenes --pred runs/cv.jsonl --pred runs/gpt.jsonl --name CV --name GPT --out runs/report
    """
    from gptdriver.reports.report import write_report

    if name and len(name) != len(pred):
        raise GptDriverError(f"{len(name)} --name for {len(pred)} --pred; give one name per predictions file or none")
    names = list(name) or [path.stem for path in pred]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise GptDriverError(f"planner names must differ, {', '.join(repeated)} repeats; name them with --name")
    scored = _split_frames(data, split, sample)
    results = {planner: _evaluated(scored, path, convention, collision, snap_small) for planner, path in zip(names, pred)}
    files = write_report(out, results)
    for planner, result in results.items():
        _say(
            f"{planner}: L2 avg {result.l2['avg']:.2f} m, collision avg {result.collision['avg']:.2f} %, "
            f"{result.invalid} invalid of {result.frames}"
        )
    _say(f"wrote {files.markdown}, {files.metrics} and {len(files.charts)} charts")


@app.command()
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


@app.command()
def merge(
    datasets: list[Path] = typer.Argument(..., help="Dataset directories to merge."),
    out: Path = typer.Option(..., "--out", help="The merged dataset directory."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
) -> None:
    """Merge datasets (e.g. four simulated environments, or simulation + NGSIM); scenes keep their splits."""
    from gptdriver.dataset.merge import merge_datasets
    from gptdriver.reports.dataset_info import dataset_info

    merge_datasets(datasets, out, overwrite=overwrite)
    summary = dataset_info(out)
    console.print(f"wrote {out}: {summary['frames']} frames, {summary['scenes']} scenes, splits {summary['splits']}")


# ---------------------------------------------------------------------------------------------
# Language: prompts, reasoning targets, fine-tuning files, tokens
# ---------------------------------------------------------------------------------------------

# Prompt options shared by export, prompt and tokens.
_SYSTEM_PROMPT = typer.Option(None, "--system-prompt", help="A text file that replaces the system message.")
_SYSTEM_VARIANT = typer.Option(
    "full", "--system-variant", help="full: role, coordinates, inputs, task and output; short: role and output."
)
_PERCEPTION_RANGE = typer.Option(
    20.0, "--perception-range", help="Leave out objects with any coordinate beyond this many metres (now or predicted)."
)
_FULL_PREDICTION = typer.Option(
    False, "--full-prediction", help="List all 6 predicted positions of each object, not only where it ends up."
)
_MOTION_HINT = typer.Option(
    False, "--motion-hint", help="Add the ego's constant-velocity rollout to the prompt (not in the paper)."
)
_ANSWER_OFFSETS = typer.Option(
    False, "--answer-offsets", help="Write the target trajectory as offsets from that rollout (needs --motion-hint)."
)
_ACCELERATION_HINT = typer.Option(
    False, "--acceleration-hint", help="Add the ego's constant-acceleration rollout to the prompt too (not in the paper)."
)
_MAP = typer.Option(
    False, "--map", help="Add the map section: the route's lane-following rollout and the adjacent lanes' offsets (not in the paper)."
)
_MEMORY = typer.Option(
    0, "--memory", min=0, help="Add the K past scenes of the dataset's train split most similar by ego status (never the "
    "frame's own scene) and what the human drove in each (Agent-Driver's memory; not in the paper).",
)
_DECIMALS = typer.Option(
    2, "--decimals", help="Decimals of every number in prompts and answers: 2 (centimetres, as GPT-Driver) or 1 (not in the paper)."
)
_NO_REASONING = typer.Option(
    False, "--no-reasoning", help="Targets hold the trajectory only, without thoughts and meta action."
)
_SAMPLES = typer.Option(
    1, "--samples", min=1, help="Local language models: plan with the coordinate-wise median of this many sampled "
    "trajectories (the reasoning stays greedy; 1: greedy decoding)."
)
_TEMPERATURE = typer.Option(0.6, "--temperature", help="Sampling temperature for --samples (0.6 scored best of those measured).")
_INDEX = typer.Option(None, "--index", help="Position of the frame in the split (0-based).")
_TOKEN = typer.Option(None, "--token", help="Token of the frame (instead of --index).")
_SPLIT_ALL = typer.Option(None, "--split", help="Look in this split only (default: all frames).")


def _prompt_encoder(
    system_prompt: Path | None,
    system_variant: str,
    perception_range: float,
    full_prediction: bool,
    motion_hint: bool,
    answer_offsets: bool,
    acceleration_hint: bool,
    decimals: int,
    map_section: bool,
    memory_k: int = 0,
    dataset=None,
):
    """The prompt encoder of the prompt options; ``--memory K`` remembers ``dataset``'s train split."""
    from gptdriver.language.prompts import PromptConfig, PromptEncoder

    experiences = None
    if memory_k:
        from gptdriver.planners.memory import ExperienceMemory

        experiences = ExperienceMemory.build(dataset.split("train")).experiences
    return PromptEncoder(
        PromptConfig(
            perception_range_m=perception_range,
            full_prediction=full_prediction,
            system_variant=system_variant,
            system_prompt_path=system_prompt,
            motion_hint=motion_hint,
            answer_offsets=answer_offsets,
            acceleration_hint=acceleration_hint,
            decimals=decimals,
            map_section=map_section,
            memory_k=memory_k,
        ),
        experiences,
    )


@app.command()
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
    no_reasoning: bool = _NO_REASONING,
    system_prompt: Path | None = _SYSTEM_PROMPT,
    system_variant: str = _SYSTEM_VARIANT,
    perception_range: float = _PERCEPTION_RANGE,
    full_prediction: bool = _FULL_PREDICTION,
    motion_hint: bool = _MOTION_HINT,
    answer_offsets: bool = _ANSWER_OFFSETS,
    acceleration_hint: bool = _ACCELERATION_HINT,
    decimals: int = _DECIMALS,
    map_section: bool = _MAP,
    price_per_million: float = typer.Option(
        8.0, "--price-per-million", help="USD per million training tokens, for the cost estimate (gpt-3.5-turbo: 8)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """Write fine-tuning examples (system, user, assistant) of a dataset split, one JSON per line.

    Prints the token counts (GPT-3.5's cl100k tokenizer) and the estimated cost of one training epoch.
    Example: gptdriver export data/nuscenes --format openai --split train --fraction 0.1 --out train10.jsonl
    """
    from gptdriver.dataset import load_dataset
    from gptdriver.language.export import check_format, export_chat_jsonl, training_frames
    from gptdriver.language.tokens import load_tokenizer

    check_format(fmt)
    if price_per_million < 0:
        raise GptDriverError(f"--price-per-million must be zero or more, got {price_per_million}")
    encoder = _prompt_encoder(
        system_prompt, system_variant, perception_range, full_prediction, motion_hint, answer_offsets,
        acceleration_hint, decimals, map_section,
    )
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
        console.print(f"skipped {len(summary.skipped_incomplete)} frames whose human future is incomplete", highlight=False)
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


@app.command()
def prompt(
    data: Path = typer.Argument(..., help="A dataset directory."),
    index: int | None = _INDEX,
    token: str | None = _TOKEN,
    split: str | None = _SPLIT_ALL,
    no_reasoning: bool = _NO_REASONING,
    system_prompt: Path | None = _SYSTEM_PROMPT,
    system_variant: str = _SYSTEM_VARIANT,
    perception_range: float = _PERCEPTION_RANGE,
    full_prediction: bool = _FULL_PREDICTION,
    motion_hint: bool = _MOTION_HINT,
    answer_offsets: bool = _ANSWER_OFFSETS,
    acceleration_hint: bool = _ACCELERATION_HINT,
    decimals: int = _DECIMALS,
    map_section: bool = _MAP,
    memory: int = _MEMORY,
) -> None:
    """Print the system, user and assistant (target) messages of one frame, exactly as exported."""
    from gptdriver.dataset import load_dataset
    from gptdriver.errors import FrameError
    from gptdriver.language.chat import build_chat, chat_prompt
    from gptdriver.language.lookup import pick_frame

    dataset = load_dataset(data)
    frame = pick_frame(dataset, index=index, token=token, split=split)
    encoder = _prompt_encoder(
        system_prompt, system_variant, perception_range, full_prediction, motion_hint, answer_offsets,
        acceleration_hint, decimals, map_section, memory, dataset,
    )
    request = chat_prompt(frame.observation, encoder, reasoning=not no_reasoning)
    try:
        assistant = build_chat(frame, encoder, reasoning=not no_reasoning).assistant
    except FrameError as exc:
        assistant = f"(no target: {exc.problem})"
    for role, text in (("system", request.system), ("user", request.user), ("assistant", assistant)):
        typer.echo(f"===== {role} ({frame.token}) =====")
        typer.echo(text)


@app.command()
def tokens(
    data: Path = typer.Argument(..., help="A dataset directory."),
    index: int | None = _INDEX,
    token: str | None = _TOKEN,
    split: str | None = _SPLIT_ALL,
    tokenizer: str = typer.Option(
        "cl100k", "--tokenizer", help="cl100k (GPT-3.5's tokenizer, offline) or a directory holding tokenizer.json."
    ),
    show_pieces: bool = typer.Option(False, "--pieces", help="Also print each message cut into tokens, with | between."),
    no_reasoning: bool = _NO_REASONING,
    system_prompt: Path | None = _SYSTEM_PROMPT,
    system_variant: str = _SYSTEM_VARIANT,
    perception_range: float = _PERCEPTION_RANGE,
    full_prediction: bool = _FULL_PREDICTION,
    motion_hint: bool = _MOTION_HINT,
    answer_offsets: bool = _ANSWER_OFFSETS,
    acceleration_hint: bool = _ACCELERATION_HINT,
    decimals: int = _DECIMALS,
    map_section: bool = _MAP,
    memory: int = _MEMORY,
) -> None:
    """How a tokenizer cuts one frame's prompt: tokens per section, and the split of each coordinate.

    GPT-Driver's insight: "23.17" becomes "23" "." "17", so the model writes metres, then centimetres.
    """
    from rich.table import Table

    from gptdriver.dataset import load_dataset
    from gptdriver.language.chat import build_chat
    from gptdriver.language.lookup import pick_frame
    from gptdriver.language.tokens import coordinate_pieces, load_tokenizer, section_token_counts

    text_tokenizer = load_tokenizer(tokenizer)
    dataset = load_dataset(data)
    frame = pick_frame(dataset, index=index, token=token, split=split)
    encoder = _prompt_encoder(
        system_prompt, system_variant, perception_range, full_prediction, motion_hint, answer_offsets,
        acceleration_hint, decimals, map_section, memory, dataset,
    )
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


# ---------------------------------------------------------------------------------------------
# Baselines: ego-status planners every comparison includes
# ---------------------------------------------------------------------------------------------


@app.command()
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
        None, "--save", help="Save the trained MLP (config.json + model.safetensors) or the memory (config.json + memory.*) here."
    ),
    load: Path | None = typer.Option(None, "--load", help="Plan with a model saved by --save instead of training one."),
    k: int | None = typer.Option(
        None, "--k", min=1, help="memory: plan with the mean future of the K nearest experiences (default 1: the nearest alone)."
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
    from gptdriver.planners.registry import baseline_names, fit_baseline, load_planner, planner_spec

    if name not in baseline_names():
        raise GptDriverError(f"unknown baseline {name!r}; choose one of {', '.join(baseline_names())}")
    trainable = planner_spec(name).trainable
    if save and load:
        raise GptDriverError("--save and --load exclude each other: --load plans with a model that is already trained")
    if (save or load) and not trainable:
        raise GptDriverError(f"{name} has nothing to train, save or load; drop --save/--load")
    if k is not None and name != "memory":
        raise GptDriverError(f"--k is the memory baseline's; {name} takes no K")
    dataset = load_dataset(data)
    frames = dataset.split(split)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to predict")
    if load:
        planner = load_planner(load)
        if planner.name != name:
            raise GptDriverError(f"{load} holds a {planner.name!r} model, not {name!r}")
        if k is not None:
            planner.config = planner.config.model_copy(update={"k": k})
    else:
        train_frames = dataset.split(train_split) if trainable else []
        if trainable and not train_frames:
            raise GptDriverError(f"{data}: training split {train_split!r} is empty; {name} has nothing to learn from")
        planner = fit_baseline(name, train_frames, seed=seed, max_epochs=epochs, progress=True, settings={} if k is None else {"k": k})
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


# ---------------------------------------------------------------------------------------------
# Language-model planner with local models: train (supervised fine-tuning) and plan
# ---------------------------------------------------------------------------------------------


def _torch_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


@app.command()
def train(
    data: Path = typer.Option(..., "--data", help="Dataset directory; trains on its train split."),
    model: str = typer.Option(
        "embedded", "--model", help="'embedded' (the small embedded model: fine-tunes the shipped checkpoint, or "
        "--from-scratch) or hf:PATH (a local causal-LM directory or hub id, fine-tuned)."
    ),
    out: Path = typer.Option(..., "--out", help="Run directory: model, tokenizer, config, checkpoints, logs, metrics."),
    fraction: float = typer.Option(1.0, "--fraction", help="Share of train scenes to use (sampled by scene, seeded)."),
    epochs: float = typer.Option(3.0, "--epochs", help="Passes over the training frames."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1, help="Optimizer steps in all (wins over --epochs)."),
    max_minutes: float | None = typer.Option(None, "--max-minutes", help="Stop cleanly after this long, saving a usable model."),
    fit_to_time: bool = typer.Option(
        False, "--fit-to-time", help="Fit the learning-rate schedule to --max-minutes, so the run ends annealed at its "
        "deadline (measured speed; the fitted step count is saved, and a resume finishes it)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed for the scene sample, weights and batches."),
    reasoning: bool = typer.Option(True, "--reasoning/--no-reasoning", help="Targets with thoughts and meta action, or the trajectory alone."),
    lora: bool = typer.Option(True, "--lora/--full", help="hf: models: LoRA adapters or full fine-tuning."),
    batch_size: int = typer.Option(8, "--batch-size", help="Examples per step (per device)."),
    lr: float | None = typer.Option(None, "--lr", help="Learning rate (default 1e-3 a new embedded model, 3e-4 the embedded model fine-tuned from a checkpoint, 2e-4 LoRA, 5e-5 full)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue an existing run from its last checkpoint, or start it over."),
    init_from: str | None = typer.Option(
        None, "--init-from", help="Embedded: a finished run to start from ('embedded', the shipped checkpoint, is the default)."
    ),
    from_scratch: bool = typer.Option(False, "--from-scratch", help="Embedded: start from random weights and a new tokenizer."),
    number_split: str | None = typer.Option(
        None, "--number-split", help="New embedded tokenizer (with --from-scratch): 'paper' (23.17 -> 23 . 17, the default) or "
        "'digits' (one token per digit)."
    ),
    size: str | None = typer.Option(
        None, "--size", help="New embedded model (with --from-scratch): tiny (smoke tests), small (3.6 M parameters, the "
        "default) or medium (11 M)."
    ),
    motion_hint: bool | None = typer.Option(
        None, "--motion-hint/--no-motion-hint", help="Put the constant-velocity rollout in the prompt (not in the paper; "
        "default: as the starting run was trained, else off)."
    ),
    answer_offsets: bool | None = typer.Option(
        None, "--answer-offsets/--absolute-answers", help="Write the target trajectory as offsets from that rollout "
        "(needs --motion-hint; not in the paper) or as absolute waypoints, as GPT-Driver does (default: as the "
        "starting run was trained, else absolute)."
    ),
    acceleration_hint: bool | None = typer.Option(
        None, "--acceleration-hint/--no-acceleration-hint", help="Put the constant-acceleration rollout in the prompt "
        "too (not in the paper; default: as the starting run was trained, else off)."
    ),
    decimals: int | None = typer.Option(
        None, "--decimals", help="Decimals of every number in prompts and answers: 2 (centimetres, as GPT-Driver) or 1 "
        "(not in the paper; fewer tokens only with --number-split digits; default: as the starting run was trained, else 2)."
    ),
    map_section: bool | None = typer.Option(
        None, "--map/--no-map", help="Put the map section (the route's lane-following rollout, the adjacent lanes' "
        "offsets) in the prompt (not in the paper; default: as the starting run was trained, else off)."
    ),
    meta_action_weight: float = typer.Option(
        1.0, "--meta-action-weight", help="Weigh the meta action's tokens this many times the other answer tokens in "
        "the train loss (not in the paper; the validation loss stays unweighted)."
    ),
    number_loss: float = typer.Option(
        0.0, "--number-loss", help="Add this weight times a regression loss on the trajectory's number tokens: the "
        "Huber loss, in metres, of each number token's expected value under the model's belief against the truth "
        "(not in the paper; 0: cross entropy alone; the validation loss stays the cross entropy)."
    ),
    bf16: bool | None = typer.Option(None, "--bf16/--no-bf16", help="bfloat16 mixed precision (default: where the GPU or CPU makes it fast)."),
    system: str | None = typer.Option(None, "--system", help="System message: full or short (default short for embedded, full for hf:)."),
    threads: int | None = typer.Option(None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."),
) -> None:
    """Fine-tune a local language model to plan (LM loss on the answers, prompt tokens masked).

    The targets are GPT-Driver's answers: reasoning and the human trajectory (or the trajectory
    alone with --no-reasoning). Checkpoints go to RUN/checkpoints and TensorBoard logs to RUN/logs; rerunning the same command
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
    from transformers.utils import logging as hf_logging

    from gptdriver.planners.lm.embedded import embedded_size
    from gptdriver.planners.lm.run import embedded_start
    from gptdriver.planners.lm.training import TrainingConfig, train_language_model

    _torch_threads(threads)
    hf_logging.disable_progress_bar()
    start = embedded_start(from_scratch, init_from) if model == "embedded" else None
    if start is not None and (size is not None or number_split is not None):
        raise GptDriverError(
            f"--size and --number-split describe a new model, but training starts from {start}; add --from-scratch"
        )
    config = TrainingConfig(
        model=model,
        fraction=fraction,
        epochs=epochs,
        max_steps=max_steps,
        max_minutes=max_minutes,
        fit_to_time=fit_to_time,
        seed=seed,
        reasoning=reasoning,
        lora=lora,
        batch_size=batch_size,
        learning_rate=lr,
        number_split=number_split or "paper",
        embedded=embedded_size(size or "small"),
        system_variant=system,
        bf16=bf16,
        init_from=start,
        motion_hint=motion_hint,
        answer_offsets=answer_offsets,
        acceleration_hint=acceleration_hint,
        decimals=decimals,
        map_section=map_section,
        meta_action_weight=meta_action_weight,
        number_loss_weight=number_loss,
    )
    result = train_language_model(data, out, config, resume=resume, console=err_console)
    m = result.metrics
    if result.resumed_from:
        console.print(f"resumed from {result.resumed_from}", highlight=False)
    evaluation = "".join(
        f", {label} {m[key]:.3f}" for key, label in (("eval_loss", "val loss"), ("eval_l2", "val L2 m")) if key in m
    )
    console.print(
        f"trained {m['parameters']:,} parameters ({m['trainable_parameters']:,} trainable) on {m['train_frames']} frames: "
        f"step {m['steps']}/{m['max_steps']}, train loss {m['train_loss']:.3f}{evaluation}, "
        f"{m['train_tokens_per_second']:.0f} tokens/s"
        + ("; stopped at the time limit (rerun to continue)" if m["stopped_by_time_limit"] else "")
        + f"; wrote {result.run_dir}",
        highlight=False,
        soft_wrap=True,
    )


@app.command()
def plan(
    model: str = typer.Option(..., "--model", help="A run directory (gptdriver train), hf:PATH, or 'embedded' (the packaged checkpoint)."),
    data: Path = typer.Option(..., "--data", help="Dataset directory."),
    out: Path = typer.Option(..., "--out", help="Predictions file (JSON lines); a rerun skips the frames already in it."),
    split: str = typer.Option("val", "--split", help="Split to plan ('all' for every frame)."),
    reasoning: bool | None = typer.Option(None, "--reasoning/--no-reasoning", help="Ask for reasoning first (default: as the run was trained)."),
    batch_size: int = typer.Option(32, "--batch-size", min=1, help="Frames decoded together."),
    constrained: bool = typer.Option(True, "--constrained/--no-constrained", help="Force the trajectory's format, so every answer parses."),
    consistent_numbers: bool = typer.Option(
        True, "--consistent-numbers/--no-consistent-numbers",
        help="Constrained decoding: where the model splits a number's integer between two neighbours (8 or 9), keep "
        "its decimals near their boundary (9.01, not 9.97).",
    ),
    median_numbers: bool = typer.Option(
        True, "--median-numbers/--mode-numbers",
        help="Greedy constrained decoding: write each part of a number (sign, integer, decimals) at the median of the "
        "model's belief over its values, not at its most likely token (with 40 % on 8, 30 % on 9 and 30 % on 12: 9).",
    ),
    weigh_meta_actions: bool | None = typer.Option(
        None, "--weigh-meta-actions/--greedy-meta-action",
        help="Constrained decoding with reasoning: after the thoughts, score every meta action, write a trajectory after "
        "each likely one and answer their mean weighted by the model's belief (the text names the most likely); "
        "--greedy-meta-action follows the greedy one alone. Default: weigh, unless --sample-reasoning.",
    ),
    limit: int | None = typer.Option(None, "--limit", min=1, help="Plan only the split's first N frames."),
    sample: int | None = typer.Option(
        None, "--sample", min=1, help="Plan only an even spread of N frames of the split (score them with evaluate --sample N)."
    ),
    max_new_tokens: int | None = typer.Option(None, "--max-new-tokens", min=1, help="Free-text budget per answer (default 384)."),
    samples: int = _SAMPLES,
    temperature: float = _TEMPERATURE,
    sample_reasoning: bool = typer.Option(
        False, "--sample-reasoning", help="With --samples: sample each answer's reasoning too, so samples may choose other "
        "meta actions (default: one greedy reasoning that all sampled trajectories follow)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the sampled trajectories (with each prompt, so batches do not matter)."),
    dtype: str = typer.Option("auto", "--dtype", help="auto (bfloat16 on GPUs and CPUs with bf16 units, else float32), float32 or bfloat16."),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="CPU threads for torch while decoding, per worker (default: one for small models such "
        "as the embedded one, whose operations are too small to split; torch's choice for larger ones)."
    ),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="Local models on a CPU: planning processes, each with its own copy of the model, each "
        "decoding whole batches (default: one per CPU core, when there are at least that many batches)."
    ),
    base_url: str | None = typer.Option(None, "--base-url", help="openai: models: an OpenAI-compatible server (vLLM, llama.cpp, gptdriver serve)."),
    concurrency: int | None = typer.Option(None, "--concurrency", min=1, help="openai: models: requests in flight at once (default 8)."),
    retry_failed: bool = typer.Option(
        True, "--retry-failed/--keep-failed",
        help="A rerun plans again the frames whose request failed in transit (network, HTTP 5xx, timeout, refused key); "
        "--keep-failed leaves them as failures. Failures of the model's answer are always final.",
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
    latency.

    Example: gptdriver plan --model runs/lm --data runs/highway --split val --out runs/lm-val.jsonl
    """
    import time

    from rich.progress import Progress
    from transformers.utils import logging as hf_logging

    from gptdriver.dataset import even_spread, load_dataset
    from gptdriver.planners.planning import plan_to_file, transport_failure_message
    from gptdriver.planners.lm.run import load_language_planner

    _torch_threads(threads)
    hf_logging.disable_progress_bar()
    if limit is not None and sample is not None:
        raise GptDriverError("choose --limit (the first N frames) or --sample (an even spread of N), not both")
    frames = load_dataset(data).split(split)[:limit]
    if sample is not None:
        frames = even_spread(frames, sample)
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to plan")
    from gptdriver.planners.lm.generation import sampling_for

    if sample_reasoning and samples == 1:
        raise GptDriverError("--sample-reasoning needs --samples K with K > 1")
    sampling = sampling_for(samples, temperature, seed, reasoning=sample_reasoning)
    backend = None
    if samples > 1 and model.startswith("openai:"):
        raise GptDriverError("--samples works with local models; openai: models decode on their server")
    if workers is not None and workers > 1 and model.startswith("openai:"):
        raise GptDriverError("--workers is for local models; openai: models take --concurrency")
    if model.startswith("openai:"):
        from gptdriver.planners.lm.openai_backend import backend_from_spec
        from gptdriver.planners.lm.planner import LanguageModelPlanner

        backend = backend_from_spec(
            model, base_url=base_url, max_concurrency=concurrency, ledger=out.with_suffix(".ledger.jsonl"), progress=False
        )
        planner = LanguageModelPlanner(backend, reasoning=True if reasoning is None else reasoning)
    else:
        options = dict(
            batch_size=batch_size, constrained=constrained, reasoning=reasoning, max_new_tokens=max_new_tokens, dtype=dtype,
            sampling=sampling, consistent_numbers=consistent_numbers, median_numbers=median_numbers,
            weigh_meta_actions=weigh_meta_actions, threads=threads,
        )
        planner = load_language_planner(model, **options)  # here too: it checks the model and names its settings
    pool = None
    if backend is None:
        from gptdriver.planners.workers import PlannerPool, default_workers

        workers = workers or default_workers(planner.backend.model.device.type, len(frames), batch_size)
        if workers > 1:
            from gptdriver.planners.lm.run import language_planner_loader

            pool = PlannerPool(language_planner_loader(model, **options), workers, threads=planner.backend.threads or 1)
    counts = {"valid": 0, "planned": 0}
    started = time.perf_counter()
    try:
        with Progress(console=err_console) as progress:
            task = progress.add_task("planning", total=len(frames))

            def on_batch(plans):
                counts["planned"] += len(plans)
                counts["valid"] += sum(p.valid for p in plans)
                progress.advance(task, len(plans))

            progress.advance(task, 0)
            outcome = plan_to_file(
                pool or planner, frames, out, batch_size=batch_size * (pool.workers if pool else 1),
                retry_failed=retry_failed, on_batch=on_batch,
            )
    finally:
        if pool is not None:
            pool.close()
    if pool is not None:
        planner.backend.stats = pool.stats
    seconds = time.perf_counter() - started
    planned = outcome.planned
    rate = f", {planned / seconds:.1f} plans/s" if planned else ""
    retried = f"; {outcome.retried} of them retried after failing in transit" if outcome.retried else ""
    console.print(
        f"planned {planned} frames ({counts['valid']} valid{retried}){rate}; {outcome.skipped} already in {out}; "
        f"reasoning {'on' if planner.reasoning else 'off'}, constrained {'on' if constrained and backend is None else 'off'}"
        + (f", {planner.backend.stats.windowed_numbers} numbers kept near a boundary" if backend is None and constrained and consistent_numbers else "")
        + (
            f", {planner.backend.stats.weighed_answers} answers weighed over several meta actions"
            if backend is None and planner.backend.weigh_meta_actions and planner.reasoning and constrained else ""
        )
        + (", numbers at the median of the model's belief" if backend is None and constrained and median_numbers and samples == 1 else "")
        + (f", median of {samples} sampled trajectories at temperature {temperature}" if samples > 1 else "")
        + (" (reasoning sampled too)" if sample_reasoning else ""),
        highlight=False,
        soft_wrap=True,
    )
    if backend is not None:
        console.print(escape(backend.usage_summary().line()), highlight=False, soft_wrap=True)
    failed = transport_failure_message(outcome, f"the same 'gptdriver plan' command with --out {out}")
    if failed:
        raise GptDriverError(failed)


# ---------------------------------------------------------------------------------------------
# Remote models: OpenAI fine-tuning, and serving our own models over an OpenAI-compatible API
# ---------------------------------------------------------------------------------------------


@app.command("finetune-openai")
def finetune_openai_command(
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
    no_reasoning: bool = _NO_REASONING,
    system_prompt: Path | None = _SYSTEM_PROMPT,
    system_variant: str = _SYSTEM_VARIANT,
    perception_range: float = _PERCEPTION_RANGE,
    full_prediction: bool = _FULL_PREDICTION,
    motion_hint: bool = _MOTION_HINT,
    answer_offsets: bool = _ANSWER_OFFSETS,
    acceleration_hint: bool = _ACCELERATION_HINT,
    decimals: int = _DECIMALS,
    map_section: bool = _MAP,
) -> None:
    """Fine-tune an OpenAI model on a dataset, as the paper did, and record the tuned model's id.

    Exports the split as chat JSONL, uploads it, creates the job and polls it until it ends.

    Every step is recorded in OUT/openai_job.json: rerunning the same command resumes, polling the
    recorded job rather than starting another. The key is read from OPENAI_API_KEY only.

    Example: gptdriver finetune-openai --data runs/highway --out runs/ft-10pct --fraction 0.1
    """
    from gptdriver.planners.lm.openai_finetune import OpenAIFinetuneConfig, finetune_openai

    encoder = _prompt_encoder(
        system_prompt, system_variant, perception_range, full_prediction, motion_hint, answer_offsets,
        acceleration_hint, decimals, map_section,
    )  # checks them
    prompt = {
        **asdict(encoder.config),
        "system_prompt_path": str(system_prompt.resolve()) if system_prompt else None,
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


@app.command()
def serve(
    model: str = typer.Option(
        ..., "--model", help="What to serve: a run directory made by 'gptdriver train', 'embedded' or hf:PATH."
    ),
    port: int = typer.Option(8000, "--port", min=0, max=65535, help="TCP port to listen on."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on; the default serves this machine only."),
    max_batch: int = typer.Option(8, "--max-batch", min=1, help="Most prompts the model answers in one batch."),
    batch_wait_ms: float = typer.Option(
        5.0, "--batch-wait-ms", min=0.0, help="How long a request waits for others to join its batch."
    ),
    faults: str | None = typer.Option(
        None, "--faults", envvar="GPTDRIVER_SERVE_FAULTS", hidden=True,
        help="Testing only: faults for the next requests, e.g. status:429:1,status:500,slow:5,malformed.",
    ),
    samples: int = _SAMPLES,
    temperature: float = _TEMPERATURE,
    seed: int = typer.Option(0, "--seed", help="Seed of the sampled trajectories (with each prompt, so answers repeat)."),
    api_key: str | None = typer.Option(
        None, "--api-key", envvar="GPTDRIVER_API_KEY", show_default=False,
        help="Require 'Authorization: Bearer KEY' on /v1/ requests (clients: OPENAI_API_KEY=KEY). Prefer the variable: "
        "a command line is visible to other users.",
    ),
) -> None:
    """Serve a language planner over HTTP: OpenAI-compatible /v1/chat/completions, /v1/plan, /health.

    Any OpenAI client can use the model through http://HOST:PORT/v1, gptdriver itself included:
    gptdriver plan --model openai:RUN-NAME --base-url http://127.0.0.1:8000/v1

    /v1/plan takes an observation as JSON and answers the planned trajectory; the API is described
    at http://HOST:PORT/docs. Stop with Ctrl+C.

    With --samples K every answer, chat or plan, carries the median of K sampled trajectories
    (as plan --samples does), at K times the trajectory's decoding cost; /health reports K.

    Unknown models get 404 model_not_found and prompts too long for the model 400
    context_length_exceeded, before any decoding; /docs states the limits on requests. Serving
    beyond this machine (--host 0.0.0.0) without --api-key is warned about.

    Example: gptdriver serve --model runs/embedded-sft --port 8000
    Example: gptdriver serve --model embedded --samples 8
    """
    from gptdriver.serving.faults import FaultInjector
    from gptdriver.serving.runs import app_for_run
    from gptdriver.serving.server import is_loopback, listen
    from gptdriver.serving.server import serve as serve_app

    from gptdriver.planners.lm.generation import sampling_for

    sampling = sampling_for(samples, temperature, seed)  # checks them before the model loads
    injector = FaultInjector.parse(faults) if faults else None
    listener = listen(host, port)
    if not api_key and not is_loopback(host):
        _warn(f"serving on {host} without --api-key: anyone who can reach this machine can use the model; "
              "set GPTDRIVER_API_KEY to require a key")
    try:
        console.print(f"loading {model}", highlight=False, soft_wrap=True)
        app_ = app_for_run(
            model, faults=injector, max_batch=max_batch, batch_wait_s=batch_wait_ms / 1000, sampling=sampling,
            api_key=api_key or None,
        )
        if injector is not None:
            err_console.print(f"[yellow]testing: injecting {injector.pending()} faults[/yellow]")
        bound = listener.getsockname()[1]
        console.print(f"serving {model} on http://{host}:{bound}/v1 (Ctrl+C stops)", highlight=False, soft_wrap=True)
        serve_app(app_, listener)
    finally:
        listener.close()


# ---------------------------------------------------------------------------------------------
# Closed loop: a planner drives in highway-env, replanning every 0.5 s
# ---------------------------------------------------------------------------------------------


@app.command("closed-loop")
def closed_loop(
    planner: str = typer.Option(
        ...,
        "--planner",
        help="embedded (the packaged checkpoint), a language-model run (gptdriver train), hf:PATH, a saved "
        "planner directory (e.g. an ego-mlp from 'gptdriver baseline ego-mlp --save'), baseline:NAME "
        "(baseline:constant-velocity, baseline:constant-acceleration, baseline:lane-velocity) or idm (the IDM/MOBIL driver the data "
        "was made of, driving itself: the reference).",
    ),
    out: Path = typer.Option(..., "--out", help="Output directory; rerunning into it resumes the run."),
    env: str | None = typer.Option(None, "--env", help="highway, merge, roundabout or intersection."),
    episodes: int = typer.Option(10, "--episodes", help="Episodes to drive (episode i has the same scene in every run)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the scenes; the same seed gives the same episodes."),
    duration: float | None = typer.Option(None, "--duration", help="Seconds the planner drives per episode (default 30)."),
    lanes: int | None = typer.Option(None, "--lanes", help="Lanes of the main road (default: the data source's)."),
    density: float | None = typer.Option(None, "--density", help="highway-env vehicles_density (highway, intersection)."),
    vehicles: int | None = typer.Option(None, "--vehicles", help="Traffic vehicles at the start."),
    preset: str | None = typer.Option(
        None, "--preset", help="dilu: DiLu's setting, highway-v0 with 4 lanes, density 2.0, 15 vehicles, 30 s."
    ),
    workers: int = typer.Option(1, "--workers", help="Episodes in parallel processes."),
    simulation_frequency: int = typer.Option(10, "--simulation-frequency", help="Hz the controller runs at (even)."),
    render_gif: bool = typer.Option(False, "--render-gif", help="Write a GIF per episode, with the plan drawn in."),
    samples: int = _SAMPLES,
    temperature: float = _TEMPERATURE,
) -> None:
    """Drive episodes in closed loop and score them: collisions (DiLu's success rate), progress,
    speed, time to collision, comfort and off-road time.

    Every 0.5 s the scene becomes an Observation (the same converter as simulate, after a 2 s
    warm-up driven by the IDM driver), the planner plans 6 waypoints (a failed plan falls back to
    constant velocity and is counted), and pure pursuit + PID track them through highway-env's
    ContinuousAction. Writes DIR/metrics.json, DIR/summary.md and per-episode plans (JSON lines).

    Example: gptdriver closed-loop --planner idm --preset dilu --episodes 20 --out runs/cl-idm
    """
    from gptdriver.closedloop.runner import ClosedLoopConfig, episode_config, run_closed_loop

    settings = ClosedLoopConfig(
        planner=planner,
        seed=seed,
        samples=samples,
        temperature=temperature,
        episode=episode_config(
            env,
            preset=preset,
            duration_s=duration,
            lanes=lanes,
            density=density,
            vehicles=vehicles,
            simulation_frequency=simulation_frequency,
        ),
    )
    report = run_closed_loop(settings, episodes, out, workers=workers, render_gif=render_gif)
    console.print(
        f"{planner} on {settings.episode.env}: success {report['success_rate']:.0%} over {report['episodes']} episodes "
        f"({report['collisions']} collisions), progress {report['mean_progress_m']:.0f} m, "
        f"speed {report['mean_speed']:.1f} m/s, plan failures {report['planner_failures']}; wrote {out / 'summary.md'}",
        highlight=False,
        soft_wrap=True,
    )


# ---------------------------------------------------------------------------------------------
# Experiments: the few-shot study (Table 2), in-context learning (Table 3), reasoning figures (Fig. 4)
# ---------------------------------------------------------------------------------------------


@experiment_app.command("few-shot")
def experiment_few_shot(
    data: Path = typer.Option(..., "--data", help="Dataset directory; methods train on shares of its train split, plan its val split."),
    out: Path = typer.Option(..., "--out", help="Experiment directory; rerunning into it resumes (finished cells are kept)."),
    fractions: str = typer.Option("0.01,0.1,0.5,1.0", "--fractions", help="Shares of the train scenes, comma-separated, each in (0, 1]."),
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
        False, "--fit-to-time", help="Fit each language-model training's schedule to --max-minutes-per-run, so it ends "
        "annealed at its deadline (as train --fit-to-time)."
    ),
    baselines: str | None = typer.Option(
        None, "--baselines", help="Baselines to include, comma-separated (default: all; analytic ones are reference rows)."
    ),
    mlp_epochs: int | None = typer.Option(None, "--mlp-epochs", min=1, help="Most epochs of the MLP baselines (default 200, early stopping)."),
    reasoning: bool = typer.Option(True, "--reasoning/--no-reasoning", help="Language-model targets with thoughts and meta action, or the trajectory alone."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Language-model training examples per step."),
    plan_batch_size: int = typer.Option(32, "--plan-batch-size", min=1, help="Frames the language model plans together."),
    max_new_tokens: int | None = typer.Option(None, "--max-new-tokens", min=1, help="Language-model free-text budget per answer (default 384)."),
    convention: str = typer.Option("uniad", "--convention", help=_CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=_COLLISION_HELP),
    samples: int = _SAMPLES,
    temperature: float = _TEMPERATURE,
    threads: int | None = typer.Option(None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."),
) -> None:
    """The paper's few-shot study (Table 2): the language model and the baselines trained on the same shares of the data.

    Every method plans and is scored on the whole val split. Each fraction's train scenes are sampled
    once (by scene, seeded) and every method trains on exactly those frames; the analytic baselines
    need no training and appear as reference rows. Writes
    OUT/few_shot.md (avg L2, avg collision and invalid share per method and fraction, as Table 2),
    OUT/few_shot.json (every number) and OUT/few_shot.png (avg L2 and collision against the fraction).
    Every cell is stored in OUT/runs/ when done: a rerun skips finished cells and resumes the
    language-model training from its last checkpoint.

    Example: gptdriver experiment few-shot --data runs/highway --fractions 0.1,0.5,1.0 --max-minutes-per-run 20 --out runs/few-shot
    """
    from transformers.utils import logging as hf_logging

    from gptdriver.experiments.common import parse_fractions
    from gptdriver.experiments.few_shot import FewShotConfig, run_few_shot
    from gptdriver.planners.lm.run import embedded_start
    from gptdriver.planners.lm.training import TrainingConfig

    _torch_threads(threads)
    hf_logging.disable_progress_bar()
    language_model = None
    if model != "none":
        # As the paper fine-tunes a pretrained GPT on each share, the embedded model starts from the shipped checkpoint.
        start = embedded_start(from_scratch) if model == "embedded" else None
        # eval_frames=0: no planning during training; the experiment plans the whole val split after it.
        language_model = TrainingConfig(
            model=model, epochs=epochs, reasoning=reasoning, batch_size=batch_size, eval_frames=0,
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
    result = run_few_shot(data, out, config, console=err_console, echo=_say)
    _say(f"{result.computed} cells computed, {result.reused} done before; wrote {result.markdown}, {result.metrics} and {result.chart}")


@experiment_app.command("icl")
def experiment_icl(
    data: Path = typer.Option(..., "--data", help="Dataset directory: exemplars come from its train split."),
    model: str = typer.Option(
        ..., "--model", help="The model prompted with exemplars: openai:MODEL (with --base-url for a compatible server), "
        "hf:PATH, a run directory of 'gptdriver train', or 'embedded'."
    ),
    out: Path = typer.Option(..., "--out", help="Experiment directory; rerunning into it skips the frames already planned."),
    k: int = typer.Option(3, "--k", min=1, help="Exemplars per prompt (GPT-3.5's context held at most 5 in the paper)."),
    selection: str = typer.Option(
        "nearest", "--selection", help="nearest: the train frames nearest in ego status (Agent-Driver's memory); random: seeded draws."
    ),
    finetuned: str | None = typer.Option(None, "--finetuned", help="A fine-tuned model to compare with (the same kinds of spec as --model)."),
    limit: int | None = typer.Option(None, "--limit", min=1, help="Plan only the first N frames of the split."),
    base_url: str | None = typer.Option(None, "--base-url", help="OpenAI-compatible server for openai: models, e.g. http://127.0.0.1:8000/v1."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random exemplar draws."),
    split: str = typer.Option("val", "--split", help="Split to plan."),
    reasoning: bool | None = typer.Option(None, "--reasoning/--no-reasoning", help="Ask for reasoning first (default: as a run was trained; on for openai:)."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Frames per batch of requests; each batch is saved when answered."),
    max_new_tokens: int | None = typer.Option(None, "--max-new-tokens", min=1, help="Local models' free-text budget per answer (default 384)."),
    convention: str = typer.Option("uniad", "--convention", help=_CONVENTION_HELP),
    collision: str = typer.Option("grid", "--collision", help=_COLLISION_HELP),
    threads: int | None = typer.Option(None, "--threads", min=1, help="CPU threads for torch (default: torch's choice)."),
) -> None:
    """The paper's in-context learning study (Table 3): a model prompted with k solved train frames, against fine-tuning.

    Each frame's prompt holds its k exemplars (prompt and target answer) as earlier chat turns; the
    fine-tuned model (--finetuned) is prompted plainly, on the same frames.

    Writes OUT/icl.md (Table 3: L2 and collision at 1/2/3 s and avg, invalid share and prompt length per
    method), OUT/icl.json, and report.md, metrics.json and charts for both. Plans are appended as each
    batch is answered: a rerun skips frames already planned (and OpenAI answers are kept in a ledger,
    so none is paid for twice). The small embedded model has no in-context ability; the output says so.

    Example: gptdriver experiment icl --data runs/highway --model openai:gpt-4o-mini --k 3 --finetuned runs/lm --limit 200 --out runs/icl
    """
    from transformers.utils import logging as hf_logging

    from gptdriver.experiments.icl import ICLConfig, run_icl

    _torch_threads(threads)
    hf_logging.disable_progress_bar()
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
            err_console.print(f"[yellow]warning:[/yellow] {escape(line[len('warning: '):])}", highlight=False, soft_wrap=True)
        else:
            _say(line)

    result = run_icl(data, out, config, console=err_console, echo=echo)
    _say(f"wrote {result.markdown}, {result.metrics} and {result.report}")


@app.command()
def viz(
    data: Path = typer.Option(..., "--data", help="Dataset directory with the frames."),
    pred: Path = typer.Option(..., "--pred", help="Predictions (.jsonl as planners write, or GPT-Driver's .pkl)."),
    out: Path = typer.Option(..., "--out", help="A .png for one frame, or a directory (--auto: always a directory)."),
    token: str | None = _TOKEN,
    index: int | None = _INDEX,
    auto: int | None = typer.Option(
        None, "--auto", help="Draw the N most telling frames: notable objects, turns, invalid outputs, collisions, largest errors."
    ),
    split: str | None = _SPLIT_ALL,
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
    plans = _load_plans(pred, dataset.frames)
    if auto is None:
        path = draw_one(dataset, plans, out, token=token, index=index, split=split, source=str(pred))
        _say(f"wrote {path}")
        return
    for path, pick in draw_auto(dataset, plans, out, auto, split=split, source=str(pred)):
        _say(f"{pick.reason}: {pick.frame.token} -> {path}")
