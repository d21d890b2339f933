"""Data: sources -> frames -> dataset. Simulated traffic, synthetic kinematics, dataset counts and
merging (the imports of recorded driving are in :mod:`gptdriver.cli.imports`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from gptdriver.cli.common import console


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
        None,
        "--density",
        help="highway-env vehicles_density (highway, default 1.5) or spawn-rate multiplier (intersection, 1.0).",
    ),
    duration: float | None = typer.Option(
        None,
        "--duration",
        help="Seconds per scene (highway 40, others 20); scenes end early when the ego leaves the map.",
    ),
    simulation_frequency: int = typer.Option(10, "--simulation-frequency", help="Physics rate in Hz, a multiple of 2."),
    prediction: str = typer.Option(
        "constant-velocity",
        "--prediction",
        help="Objects' predicted futures: constant-velocity, constant-deceleration (a car that is slowing keeps "
        "slowing at its current rate until it stops), constant-turn-rate (that, and it keeps turning at its "
        "current yaw rate) or noisy-gt (the true future plus error).",
    ),
    prediction_noise: float = typer.Option(
        0.3, "--prediction-noise", help="noisy-gt: position error, m per s of horizon."
    ),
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


def kinematics(
    out: Path = typer.Option(..., "--out", help="Dataset directory to write (atomically)."),
    frames: int = typer.Option(5000, "--frames", help="Frames to write; each is its own scene."),
    seed: int = typer.Option(0, "--seed", help="The same seed writes the same frames."),
    max_speed: float = typer.Option(35.0, "--max-speed", help="Speeds are drawn uniformly in [0, this] m/s."),
    min_acceleration: float = typer.Option(-5.0, "--min-acceleration", help="Hardest braking drawn, m/s^2."),
    max_acceleration: float = typer.Option(3.0, "--max-acceleration", help="Hardest acceleration drawn, m/s^2."),
    max_yaw_rate: float = typer.Option(
        0.5,
        "--max-yaw-rate",
        help="Largest |yaw rate| drawn, rad/s; capped so lateral acceleration stays under 4 m/s^2.",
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
