"""Simulate highway-env scenes with a human-like ego and write them as a dataset.

Each scene is independent: its seed is derived from the run's seed and the scene's index only, so
the dataset is the same byte for byte whatever the number of worker processes. Finished scenes
are kept as they come (:class:`~gptdriver.dataset.scenes.SceneStore`), so a killed run resumes
scene by scene and writes the dataset an uninterrupted run writes.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from gptdriver.dataset.scenes import SceneStore
from gptdriver.errors import DatasetError, GptDriverError
from gptdriver.frames.types import FUTURE_STEPS, STEP_SECONDS, Frame
from gptdriver.partials import sweep_stale_partials
from gptdriver.sources.highway.config import SAMPLE_HZ, SimulationConfig
from gptdriver.workers import process_pool

HARD_BRAKE_MPS2 = -2.0


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def scene_seed(seed: int, scene: int) -> int:
    """The seed of one scene, from the run's seed and the scene index alone."""
    return int(np.random.SeedSequence([seed, scene]).generate_state(1, dtype=np.uint32)[0])


def scene_name(env: str, seed: int, scene: int) -> str:
    return f"{env}-s{seed}-{scene:04d}"


@dataclass
class SceneResult:
    """One simulated scene: its frames and what happened in it."""

    scene: int
    frames: list[Frame]
    samples: int
    ended: str  # "duration", "left the map" or "crash"
    route: str | None
    ego_crashed: bool
    ego_lane_changes: int
    ego_hard_brakes: int  # samples where the ego decelerated harder than 2 m/s^2


def _lane_changes(lanes: list[str]) -> int:
    """Changes of lane within one road (``from>to`` equal, lane id different)."""
    roads = [lane.rsplit(">", 1) for lane in lanes]
    return sum(1 for (a, i), (b, j) in zip(roads, roads[1:]) if a == b and i != j)


def simulate_scene(config: SimulationConfig, scene: int, destination: str | None = None) -> SceneResult:
    """Drive one scene and convert every sample with 2 s of history and 3 s of future to a Frame.

    ``config`` must be resolved; ``destination`` overrides the ego's exit (see ``build_scene``).
    """
    from gptdriver.sources.highway.convert import frame_at, frame_steps
    from gptdriver.sources.highway.ego import build_scene, leaving_map
    from gptdriver.sources.highway.recorder import VehicleRecorder

    env, ego, route = build_scene(config, scene_seed(config.seed, scene), destination)
    recorder = VehicleRecorder(scene_name(config.env, config.seed, scene), ego)
    recorder.record(env.road, env.time)
    idle = env.action_type.actions_indexes["IDLE"]  # ignored: the IDM ego decides for itself
    crash_step, ended = None, "duration"
    for step in range(1, int(config.duration * SAMPLE_HZ + 1e-9) + 1):
        env.step(idle)
        recorder.record(env.road, env.time)
        if crash_step is None and ego.crashed:
            crash_step = step
        if crash_step is not None and step >= crash_step + FUTURE_STEPS:
            ended = "crash"  # the crash moment has its 3 s of future; a crashed car only stops
            break
        if leaving_map(ego):
            ended = "left the map"
            break
    env.close()

    log = recorder.log
    model = config.prediction_model()
    frames = [
        frame_at(
            log,
            step,
            prediction=model,
            rng=np.random.default_rng([config.seed, scene, step]),
            source=config.source,
            object_range_m=config.object_range_m,
        )
        for step in frame_steps(log)
    ]
    ego_speeds = np.array([sample.speeds[sample.index_of(log.ego_id)] for sample in log.samples])
    return SceneResult(
        scene=scene,
        frames=frames,
        samples=len(log),
        ended=ended,
        route=route,
        ego_crashed=crash_step is not None,
        ego_lane_changes=_lane_changes([sample.lanes[sample.index_of(log.ego_id)] for sample in log.samples]),
        ego_hard_brakes=int(np.sum(np.diff(ego_speeds) / STEP_SECONDS < HARD_BRAKE_MPS2)),
    )


def check_output(out: Path, overwrite: bool) -> None:
    """Fail before simulating if the dataset could not be written to ``out``."""
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} already exists; pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out} exists and is not a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tempfile.mkdtemp(prefix=f".{out.name}.probe-", dir=out.parent))
    except OSError as exc:
        raise DatasetError(f"cannot write to {out.parent}: {exc.strerror or exc}") from None


def _run_scenes(config: SimulationConfig, workers: int, show_progress: bool, store: SceneStore) -> list[SceneResult]:
    """Every scene's result: those ``store`` holds from a killed run, the others simulated (and stored)."""
    columns = (
        TextColumn(f"simulating {config.env}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("scenes, {task.fields[frames]} frames"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    results: dict[int, SceneResult] = {}
    for scene, (frames, report) in store.finished().items():
        try:
            if scene < config.scenes:
                results[scene] = SceneResult(scene=scene, frames=frames, **report)
        except TypeError:
            pass  # stored by another version of gptdriver: simulated again
    todo = [scene for scene in range(config.scenes) if scene not in results]
    with Progress(*columns, console=Console(stderr=True), disable=not show_progress) as progress:
        task = progress.add_task("scenes", total=config.scenes, completed=len(results), frames=0)

        def done(result: SceneResult) -> None:
            report = {k: v for k, v in asdict(result).items() if k not in ("scene", "frames")}
            store.save(result.scene, result.frames, report)
            results[result.scene] = result
            progress.update(task, advance=1, frames=sum(len(r.frames) for r in results.values()))

        if workers == 1 or len(todo) <= 1:
            for scene in todo:
                done(simulate_scene(config, scene))
        else:
            # Fresh interpreters, so no highway-env class state leaks in; they die with this process.
            with process_pool(min(workers, len(todo))) as pool:
                futures = [pool.submit(simulate_scene, config, scene) for scene in todo]
                try:
                    for future in as_completed(futures):
                        done(future.result())
                except BaseException:
                    for future in futures:
                        future.cancel()
                    raise
    return [results[scene] for scene in range(config.scenes)]


def summarise(results: list[SceneResult]) -> dict:
    """Per-run counts for the manifest and the command's report."""
    ended: dict[str, int] = {}
    routes: dict[str, int] = {}
    for result in results:
        ended[result.ended] = ended.get(result.ended, 0) + 1
        if result.route is not None:
            routes[result.route] = routes.get(result.route, 0) + 1
    return {
        "scenes": len(results),
        "samples": sum(r.samples for r in results),
        "frames": sum(len(r.frames) for r in results),
        "scenes_with_ego_crash": sum(r.ego_crashed for r in results),
        "ego_lane_changes": sum(r.ego_lane_changes for r in results),
        "ego_hard_brakes": sum(r.ego_hard_brakes for r in results),
        "scene_ends": dict(sorted(ended.items())),
        "routes": dict(sorted(routes.items())),
    }


def simulate_dataset(
    config: SimulationConfig,
    out: str | Path,
    *,
    workers: int | None = None,
    val_fraction: float = 0.2,
    overwrite: bool = False,
    show_progress: bool = True,
) -> dict:
    """Simulate ``config.scenes`` scenes and write them to ``out`` as a dataset. Returns the summary."""
    from gptdriver.dataset import write_dataset

    config = config.resolved()
    workers = default_workers() if workers is None else workers
    if workers <= 0:
        raise GptDriverError(f"--workers must be positive, got {workers}")
    if not 0.0 <= val_fraction < 1.0:
        raise GptDriverError(f"--val-fraction must be in [0, 1), got {val_fraction}")
    out = Path(out)
    sweep_stale_partials(out)
    check_output(out, overwrite)

    # Scene i depends on the settings and i alone, so a rerun with more --scenes keeps the ones done.
    store = SceneStore(out, {key: value for key, value in config.as_dict().items() if key != "scenes"})
    results = _run_scenes(config, workers, show_progress, store)
    frames = [frame for result in results for frame in result.frames]
    if not frames:
        raise GptDriverError(
            f"the {config.scenes} scene(s) gave no frames: every scene ended within 5 s (2 s history + 3 s future)"
        )
    summary = summarise(results)
    write_dataset(
        out,
        frames,
        source=config.source,
        config=config.as_dict(),
        seed=config.seed,
        val_fraction=val_fraction,
        overwrite=overwrite,
        extra={"simulation": summary},
    )
    store.remove()
    return summary
