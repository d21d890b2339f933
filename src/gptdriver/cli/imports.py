"""Import recorded driving as datasets: NGSIM through CommonRoad, nuScenes (the [nuscenes] extra)
and GPT-Driver's cached nuScenes frames (``gptdriver import ...``)."""

from __future__ import annotations

from pathlib import Path

import typer

from gptdriver.cli.common import console, say


def import_commonroad(
    paths: list[Path] = typer.Argument(
        ...,
        help="CommonRoad scenario files (.xml or .xml.gz) or directories holding them, e.g. shared/data/ngsim/us101.",
    ),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    radius: float = typer.Option(
        50.0, "--radius", help="Other vehicles within this many metres become the ego's objects."
    ),
    min_speed: float = typer.Option(
        0.0, "--min-speed", help="Skip egos slower than this (m/s), e.g. 1 to drop standstills."
    ),
    prediction: str = typer.Option(
        "noisy-gt",
        "--prediction",
        help="Objects' predicted futures: noisy-gt (recorded future plus error) or constant-velocity.",
    ),
    prediction_noise: float = typer.Option(
        0.3, "--prediction-noise", help="noisy-gt position error, metres per second of horizon."
    ),
    prediction_miss_rate: float = typer.Option(
        0.05, "--prediction-miss-rate", help="noisy-gt share of objects without a prediction."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed for the predictions and the split."),
    val_fraction: float = typer.Option(
        0.2, "--val-fraction", help="Most share of frames in val (whole recording groups go there)."
    ),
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
        console.print(
            f"no trajectories (no frames) in {len(stats['files_without_trajectories'])} files: {names}",
            highlight=False,
            markup=False,
        )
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


def import_nuscenes(
    dataroot: Path = typer.Option(
        ..., "--dataroot", help="The nuScenes folder: holds VERSION/ (the tables) and maps/."
    ),
    version: str = typer.Option("v1.0-mini", "--version", help="v1.0-mini, v1.0-trainval or v1.0-test."),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    cache_out: Path | None = typer.Option(
        None, "--cache-out", help="Also write GPT-Driver's cached_nuscenes_info.pkl and split.json here."
    ),
    can_bus: Path | None = typer.Option(
        None, "--can-bus", help="Folder holding the CAN bus expansion's can_bus/ (default: --dataroot); optional."
    ),
    maps: bool = typer.Option(
        False,
        "--maps",
        help="Give every frame its road map (lanes within 100 m and the route) from the map expansion, "
        "--dataroot/maps/expansion/LOCATION.json; required there when set.",
    ),
    prediction: str = typer.Option(
        "noisy-gt",
        "--prediction",
        help="Objects' predicted futures: noisy-gt (annotated future plus error) or constant-velocity.",
    ),
    prediction_noise: float = typer.Option(
        0.3, "--prediction-noise", help="noisy-gt position error, metres per second of horizon."
    ),
    prediction_miss_rate: float = typer.Option(
        0.05, "--prediction-miss-rate", help="noisy-gt share of objects without a prediction."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed for the predictions."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """nuScenes key frames as frames, in the current LIDAR_TOP frame (x right, y forward), as VAD converts them.

    Every sample of the official split scenes becomes a frame (train/val; mini_train/mini_val for
    v1.0-mini); frames near a scene's end have a partly masked future. With --maps each frame also
    gets the lanes near the ego and the route its command takes (docs/maps.md). Needs the [nuscenes]
    extra: pip install 'gptdriver[nuscenes]' (nuscenes-devkit pins old dependencies: best in its own environment).

    Example: gptdriver import nuscenes --dataroot data/nuscenes --version v1.0-mini --maps --out runs/nuscenes-mini
    """
    from gptdriver.sources.nuscenes import NuScenesImportConfig, import_nuscenes

    config = NuScenesImportConfig(
        dataroot=dataroot,
        version=version,
        can_bus_root=can_bus,
        maps=maps,
        prediction=prediction,
        prediction_noise=prediction_noise,
        prediction_miss_rate=prediction_miss_rate,
        seed=seed,
    )
    stats = import_nuscenes(config, out, cache_out=cache_out, overwrite=overwrite, progress=True).stats
    if stats["scenes_outside_splits"]:
        console.print(
            f"skipped {len(stats['scenes_outside_splits'])} scenes outside the official splits",
            highlight=False,
            markup=False,
        )
    console.print(
        f"wrote {stats['frames']} frames of {stats['scenes']} scenes to {out} "
        f"({stats['frames_with_full_future']} with all 6 future steps, "
        f"{stats['frames_with_can_bus']} with CAN bus data"
        + (f", {stats['frames_with_map']} with a map" if maps else "")
        + "); "
        f"objects per frame: mean {stats['objects_per_frame']['mean']}; {stats['seconds']} s",
        highlight=False,
        markup=False,
    )
    if cache_out is not None:
        console.print(f"wrote GPT-Driver's cache to {cache_out}", highlight=False, markup=False)


def import_gptdriver_cache(
    pkl: Path = typer.Option(
        ..., "--pkl", help="GPT-Driver's cached_nuscenes_info.pkl: {sample token: dict of arrays}."
    ),
    split: Path = typer.Option(..., "--split", help='GPT-Driver\'s split.json: {"train": [tokens], "val": [tokens]}.'),
    out: Path = typer.Option(..., "--out", help="Dataset directory to write."),
    scene_map: Path | None = typer.Option(
        None,
        "--scene-map",
        help="JSON {token: scene name} to group frames by scene (default: each token is its own scene).",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
) -> None:
    """GPT-Driver's cache as a dataset, keeping split.json's splits; only tokens split.json names are imported.

    Box sizes and VAD's stored yaw are converted to gptdriver's frame; the cache has no future yaw, so
    future boxes keep their heading. Category names (vehicle.car, human.pedestrian.adult, ...) decide
    which objects the collision metrics count.

    Example: gptdriver import gptdriver-cache --pkl data/cached_nuscenes_info.pkl --split data/split.json
    --out runs/nuscenes
    """
    from gptdriver.sources.gptdriver_cache.importer import import_gptdriver_cache

    summary = import_gptdriver_cache(pkl, split, out, scene_map=scene_map, overwrite=overwrite, progress=True)
    splits = ", ".join(f"{name} {count}" for name, count in summary.split_frames.items())
    say(f"wrote {summary.frames} frames ({splits}) in {summary.scenes} scenes to {summary.path}")
    for note in summary.notes:
        say(f"note: {note}")
