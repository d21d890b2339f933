"""``gptdriver import commonroad``: recorded traffic (e.g. NGSIM US-101) as a gptdriver dataset.

Steps: read the scenario files (in parallel), recognise vehicles that several files share
(:mod:`~gptdriver.sources.commonroad.dedup`), keep each ego moment once, build the frames
(:mod:`~gptdriver.sources.commonroad.frames`), split and write.

Splits keep related traffic together: maps whose files share a vehicle (files of one map id always
do) form one recording group, and groups, never single frames or files, are assigned to train or
val. Otherwise a vehicle seen in two crops could train on one and be validated on the other.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from gptdriver.dataset import write_dataset
from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import make_prediction_model, prediction_without_motion
from gptdriver.frames.types import Frame
from gptdriver.sources.commonroad.dedup import match_vehicles, select_frames
from gptdriver.sources.commonroad.frames import SOURCE, build_frame, frame_columns, frame_token, steps_per_sample
from gptdriver.sources.commonroad.reader import RecordedScenario, find_scenario_files, natural_key, read_scenario
from gptdriver.sources.seeding import frame_rng
from gptdriver.workers import process_pool


@dataclass(frozen=True)
class CommonRoadImportConfig:
    """How recorded traffic becomes frames.

    radius_m: other vehicles within this distance of the ego become its objects.
    min_speed: egos slower than this (m/s, recorded speed at t) are skipped.
    prediction: the objects' predicted futures (``noisy-gt`` or ``constant-velocity``), seeded by ``seed``.
    val_fraction: the most frames the val split may hold, as a share (whole recording groups go there).
    workers: processes reading files (1 reads in this process).
    """

    radius_m: float = 50.0
    min_speed: float = 0.0
    prediction: str = "noisy-gt"
    prediction_noise: float = 0.3
    prediction_miss_rate: float = 0.05
    seed: int = 0
    val_fraction: float = 0.2
    workers: int = 2

    def validated(self) -> CommonRoadImportConfig:
        if not self.radius_m > 0:
            raise GptDriverError(f"--radius must be positive, got {self.radius_m}")
        if self.min_speed < 0:
            raise GptDriverError(f"--min-speed must be >= 0, got {self.min_speed}")
        if self.seed < 0:
            raise GptDriverError(f"--seed must be >= 0, got {self.seed}")
        if self.workers < 1:
            raise GptDriverError(f"--workers must be at least 1, got {self.workers}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise GptDriverError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        prediction_without_motion(
            self.prediction, self.prediction_noise, self.prediction_miss_rate, "the CommonRoad import"
        )
        return self


@dataclass
class CommonRoadImport:
    """The frames of an import, their splits (scene ids), and what happened on the way."""

    frames: list[Frame]
    splits: dict[str, list[str]]
    stats: dict = field(default_factory=dict)


def _read_all(files: list[Path], workers: int, progress: bool) -> list[RecordedScenario]:
    console = Console(stderr=True)
    with Progress(
        TextColumn("reading CommonRoad files"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[name]}"),
        console=console,
        disable=not progress,
        transient=False,
    ) as bar:
        task = bar.add_task("read", total=len(files), name="")
        if workers == 1 or len(files) == 1:
            scenarios = []
            for path in files:
                scenarios.append(read_scenario(path))
                bar.update(task, advance=1, name=path.name)
            return scenarios
        # Spawned: safe whatever the parent imported; each worker pays one commonroad import.
        with process_pool(min(workers, len(files))) as pool:
            scenarios = []
            for path, scenario in zip(files, pool.map(read_scenario, files)):
                scenarios.append(scenario)
                bar.update(task, advance=1, name=path.name)
            return scenarios


def _recording_groups(scenarios: list[RecordedScenario], vehicle_of: list[np.ndarray]) -> dict[str, str]:
    """map id -> recording group name: maps linked by a shared vehicle, joined with '+'."""
    parent: dict[str, str] = {s.map_id: s.map_id for s in scenarios}

    def root(map_id: str) -> str:
        while parent[map_id] != map_id:
            map_id = parent[map_id]
        return map_id

    maps_of_vehicle: dict[int, set[str]] = defaultdict(set)
    for s, scenario in enumerate(scenarios):
        for row in range(len(scenario)):
            maps_of_vehicle[int(vehicle_of[s][row])].add(scenario.map_id)
    for maps in maps_of_vehicle.values():
        first, *rest = sorted(maps)
        for other in rest:
            parent[root(other)] = root(first)
    members: dict[str, list[str]] = defaultdict(list)
    for map_id in parent:
        members[root(map_id)].append(map_id)
    names = {r: "+".join(sorted(m, key=natural_key)) for r, m in members.items()}
    return {map_id: names[root(map_id)] for map_id in parent}


def split_groups(frames_per_group: Counter, val_fraction: float, seed: int) -> dict[str, list[str]]:
    """Recording groups into train and val, with at most ``val_fraction`` of the frames in val.

    Groups differ in size by an order of magnitude, so a share of groups would give a share of
    frames far from the one asked. Groups are taken in a seeded, order-free pseudo-random order and
    go to val while they fit; with two or more groups and nothing fitting, the smallest goes.
    """
    target = val_fraction * sum(frames_per_group.values())

    def rank(group: str) -> bytes:
        return hashlib.sha256(f"{seed}:{group}".encode()).digest()

    val: list[str] = []
    in_val = 0
    for group in sorted(frames_per_group, key=rank):
        if in_val + frames_per_group[group] <= target:
            val.append(group)
            in_val += frames_per_group[group]
    if not val and val_fraction > 0 and len(frames_per_group) >= 2:
        val.append(min(frames_per_group, key=lambda g: (frames_per_group[g], g)))
    return {"train": sorted(g for g in frames_per_group if g not in val), "val": sorted(val)}


def load_commonroad_frames(
    paths: list[str | Path], config: CommonRoadImportConfig = CommonRoadImportConfig(), progress: bool = False
) -> CommonRoadImport:
    """Frames from CommonRoad files or directories (see the module docstring)."""
    config = config.validated()
    started = time.perf_counter()
    files = find_scenario_files([Path(p) for p in paths])
    scenarios = _read_all(files, config.workers, progress)
    empty = [s.name for s in scenarios if len(s) == 0]
    scenarios = [s for s in scenarios if len(s)]
    if not scenarios:
        raise GptDriverError(
            f"no frames found: none of the {len(files)} files has recorded trajectories "
            "(set-based predictions such as *_S-1.xml give no frames)"
        )

    matches = match_vehicles(scenarios)
    candidates = {
        (s, r): frame_columns(scenario, r) for s, scenario in enumerate(scenarios) for r in range(len(scenario))
    }
    gaps = {s: steps_per_sample(scenario) for s, scenario in enumerate(scenarios)}
    n_candidates = sum(len(c) for c in candidates.values())
    kept = select_frames(candidates, matches, gaps)
    fast = [(s, r, c) for s, r, c in kept if scenarios[s].speeds[r, c] >= config.min_speed]
    if not fast:
        why = (
            f"all {len(kept)} egos are slower than --min-speed {config.min_speed} m/s"
            if kept
            else "no vehicle is recorded for 2 s before and 3 s after a moment"
        )
        raise GptDriverError(f"no frames found in {len(files)} files: {why}")

    model = make_prediction_model(config.prediction, config.prediction_noise, config.prediction_miss_rate)
    frames = []
    for s, r, c in fast:
        rng = frame_rng(config.seed, frame_token(scenarios[s], r, c))
        frames.append(build_frame(scenarios[s], r, c, radius_m=config.radius_m, prediction=model, rng=rng))

    group_of_map = _recording_groups(scenarios, matches.vehicle)
    scene_groups: dict[str, str] = {}
    for frame, (s, _, _) in zip(frames, fast):
        scene_groups[frame.scene_id] = group_of_map[scenarios[s].map_id]
    group_splits = split_groups(Counter(scene_groups[f.scene_id] for f in frames), config.val_fraction, config.seed)
    split_of_group = {g: name for name, groups in group_splits.items() for g in groups}
    splits = {name: sorted(s for s, g in scene_groups.items() if split_of_group[g] == name) for name in group_splits}

    neighbours = np.array([len(f.objects) for f in frames])
    stats = {
        "files": len(files),
        "files_without_trajectories": empty,
        "tracks": sum(len(s) for s in scenarios),
        "distinct_vehicles": matches.n_vehicles,
        "candidate_frames": n_candidates,
        "duplicate_frames_removed": n_candidates - len(kept),
        "slower_than_min_speed": len(kept) - len(fast),
        "frames": len(frames),
        "recording_groups": len(set(group_of_map.values())),
        "val_groups": group_splits["val"],
        "val_frames": sum(1 for f in frames if split_of_group[scene_groups[f.scene_id]] == "val"),
        "objects_per_frame": {
            "mean": round(float(neighbours.mean()), 2),
            "median": float(np.median(neighbours)),
            "min": int(neighbours.min()),
            "max": int(neighbours.max()),
        },
        "seconds": round(time.perf_counter() - started, 1),
    }
    return CommonRoadImport(frames=frames, splits=splits, stats=stats)


def import_commonroad(
    paths: list[str | Path],
    out: str | Path,
    config: CommonRoadImportConfig = CommonRoadImportConfig(),
    overwrite: bool = False,
    progress: bool = False,
) -> CommonRoadImport:
    """Read CommonRoad files and write their frames as a dataset at ``out``."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise GptDriverError(f"{out} already exists; pass --overwrite to replace it")
    result = load_commonroad_frames(paths, config, progress=progress)
    write_dataset(
        out,
        result.frames,
        source=SOURCE,
        config={**asdict(config), "paths": [str(p) for p in paths]},
        seed=config.seed,
        splits=result.splits,
        overwrite=overwrite,
        extra={"import": result.stats},
    )
    return result
