"""``gptdriver import nuscenes``: every key frame of the official nuScenes splits as a Frame.

Needs the ``[nuscenes]`` extra (nuscenes-devkit, which pins old versions of numpy or shapely by
release), imported only when used.
Scenes keep the official split (``create_splits_scenes``): train/val for v1.0-trainval,
mini_train/mini_val for v1.0-mini (named train and val here). ``--cache-out`` also writes
GPT-Driver's ``cached_nuscenes_info.pkl`` and ``split.json`` for the same frames. ``--maps`` gives
every frame its road map from the map expansion (``maps/expansion/<location>.json``, :mod:`.lanes`).
"""

from __future__ import annotations

import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from gptdriver.dataset import write_dataset
from gptdriver.errors import GptDriverError
from gptdriver.frames.object_prediction import make_prediction_model, prediction_without_motion
from gptdriver.frames.types import Frame
from gptdriver.io import write_bytes_atomically, write_json_atomically
from gptdriver.sources.gptdriver_cache.convert import frame_to_cache_entry
from gptdriver.sources.nuscenes.can_bus import CanBus
from gptdriver.sources.nuscenes.convert import LIDAR, SOURCE, sample_to_frame, sensor_pose
from gptdriver.sources.nuscenes.lanes import expansion_path, open_map, require_expansion, scene_lane_graph
from gptdriver.sources.seeding import frame_rng

# Version -> (our split name, the devkit's split name) pairs.
VERSION_SPLITS = {
    "v1.0-mini": (("train", "mini_train"), ("val", "mini_val")),
    "v1.0-trainval": (("train", "train"), ("val", "val")),
    "v1.0-test": (("test", "test"),),
}
CACHE_FILE = "cached_nuscenes_info.pkl"
CACHE_SPLIT_FILE = "split.json"
INSTALL_HINT = "pip install 'gptdriver[nuscenes]' (it pins old dependencies: best in its own virtual environment)"
NO_MAP = "none: imported without --maps (the nuScenes map expansion)"


@dataclass(frozen=True)
class NuScenesImportConfig:
    """dataroot: the nuScenes folder (holding ``VERSION/`` and ``maps/``); version: e.g. v1.0-mini.

    can_bus_root: the folder holding the CAN bus expansion's ``can_bus/`` (default: dataroot);
    without it, frames have no CAN fields. maps: give every frame its road map from the map
    expansion in ``dataroot/maps/expansion/`` (required there when set).
    """

    dataroot: Path
    version: str = "v1.0-mini"
    can_bus_root: Path | None = None
    maps: bool = False
    prediction: str = "noisy-gt"
    prediction_noise: float = 0.3
    prediction_miss_rate: float = 0.05
    seed: int = 0

    def validated(self) -> NuScenesImportConfig:
        if self.version not in VERSION_SPLITS:
            raise GptDriverError(f"unknown nuScenes version {self.version!r}; choose {', '.join(VERSION_SPLITS)}")
        if self.seed < 0:
            raise GptDriverError(f"--seed must be >= 0, got {self.seed}")
        prediction_without_motion(
            self.prediction, self.prediction_noise, self.prediction_miss_rate, "the nuScenes import"
        )
        tables = Path(self.dataroot) / self.version
        if not Path(self.dataroot).is_dir():
            raise GptDriverError(f"{self.dataroot}: no such nuScenes directory")
        if not tables.is_dir():
            present = sorted(p.name for p in Path(self.dataroot).iterdir() if p.name in VERSION_SPLITS)
            raise GptDriverError(f"{tables}: no such folder; {self.dataroot} holds versions {present or 'none'}")
        return self


@dataclass
class NuScenesImport:
    frames: list[Frame]
    splits: dict[str, list[str]]
    stats: dict = field(default_factory=dict)


def _devkit():
    try:
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError as exc:
        raise GptDriverError(f"importing nuScenes needs nuscenes-devkit ({exc}): {INSTALL_HINT}") from None
    return NuScenes, create_splits_scenes


def open_nuscenes(dataroot: str | Path, version: str):
    """The devkit's NuScenes for ``dataroot``/``version``; tables that do not load are a GptDriverError."""
    NuScenes, _ = _devkit()
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (OSError, ValueError, KeyError, AssertionError) as exc:  # missing or malformed tables, maps
        raise GptDriverError(
            f"{Path(dataroot) / version}: cannot load the nuScenes tables ({type(exc).__name__}: {exc})"
        ) from None


def _scene_samples(nusc, scene: dict) -> list[str]:
    tokens, token = [], scene["first_sample_token"]
    while token:
        tokens.append(token)
        token = nusc.get("sample", token)["next"]
    return tokens


def _scene_location(nusc, scene: dict) -> str:
    return nusc.get("log", scene["log_token"])["location"]


def open_maps(nusc, dataroot: Path, scenes: list[dict]) -> dict:
    """The devkit's NuScenesMap of every location the scenes were driven in; any missing is a GptDriverError."""
    locations = sorted({_scene_location(nusc, scene) for scene in scenes})
    for location in locations:  # every file checked before the first (large) one is read
        require_expansion(dataroot, location)
    return {location: open_map(dataroot, location) for location in locations}


def load_nuscenes_frames(config: NuScenesImportConfig, progress: bool = False) -> NuScenesImport:
    """Frames of every sample in the version's official splits."""
    _, create_splits_scenes = _devkit()  # first: without the devkit nothing else matters
    config = config.validated()
    started = time.perf_counter()
    nusc = open_nuscenes(config.dataroot, config.version)
    official = create_splits_scenes()
    split_of_scene = {scene: ours for ours, theirs in VERSION_SPLITS[config.version] for scene in official[theirs]}
    scenes = sorted((s for s in nusc.scene if s["name"] in split_of_scene), key=lambda s: s["name"])
    outside = sorted(s["name"] for s in nusc.scene if s["name"] not in split_of_scene)
    if not scenes:
        raise GptDriverError(
            f"{config.dataroot}/{config.version}: no frames found: none of its {len(nusc.scene)} scenes is in "
            f"the official {config.version} splits"
        )

    can_root = Path(config.can_bus_root or config.dataroot)
    can = CanBus(can_root) if CanBus.available(can_root) else None
    maps = open_maps(nusc, Path(config.dataroot), scenes) if config.maps else {}
    model = make_prediction_model(config.prediction, config.prediction_noise, config.prediction_miss_rate)
    frames: list[Frame] = []
    with Progress(
        TextColumn("converting nuScenes samples"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=not progress,
    ) as bar:
        task = bar.add_task("samples", total=sum(s["nbr_samples"] for s in scenes))
        for scene in scenes:
            samples = [nusc.get("sample", token) for token in _scene_samples(nusc, scene)]
            for sample in samples:
                if LIDAR not in sample["data"]:
                    raise GptDriverError(
                        f"{config.dataroot}/{config.version}: sample {sample['token']} has no {LIDAR} data"
                    )
            graph = None
            if maps:
                # The static map round all of the scene's poses, queried once; each frame sees its own 100 m.
                positions = np.array([sensor_pose(nusc, sample).origin[:2] for sample in samples])
                graph = scene_lane_graph(maps[_scene_location(nusc, scene)], positions)
            for sample in samples:
                state = can.state(scene["name"], sample["timestamp"]) if can else None
                rng = frame_rng(config.seed, sample["token"])
                frames.append(sample_to_frame(nusc, sample["token"], scene["name"], state, model, rng, graph))
                bar.update(task, advance=1)

    splits = {
        ours: sorted(s["name"] for s in scenes if split_of_scene[s["name"]] == ours)
        for ours, _ in VERSION_SPLITS[config.version]
    }
    objects = np.array([len(f.objects) for f in frames])
    stats = {
        "version": config.version,
        "scenes": len(scenes),
        "scenes_outside_splits": outside,
        "frames": len(frames),
        "frames_with_full_future": int(sum(f.truth.future_mask.all() for f in frames)),
        "frames_with_can_bus": int(sum(f.ego.can_speed is not None for f in frames)),
        "can_bus": str(can_root / "can_bus") if can else None,
        "maps": {location: str(expansion_path(config.dataroot, location)) for location in maps} or None,
        "frames_with_map": int(sum(f.observation.road_map is not None for f in frames)),
        "objects_per_frame": {"mean": round(float(objects.mean()), 2), "max": int(objects.max())},
        "seconds": round(time.perf_counter() - started, 1),
    }
    return NuScenesImport(frames=frames, splits=splits, stats=stats)


def write_gptdriver_cache(out: str | Path, frames: list[Frame], splits: dict[str, list[str]]) -> Path:
    """GPT-Driver's ``cached_nuscenes_info.pkl`` (sample token -> entry) and ``split.json`` (tokens per split)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GptDriverError(f"cannot write to {out}: {exc.strerror or exc}") from None
    split_of_scene = {scene: name for name, scenes in splits.items() for scene in scenes}
    entries = {frame.token: frame_to_cache_entry(frame) for frame in frames}
    tokens = {name: [f.token for f in frames if split_of_scene.get(f.scene_id) == name] for name in splits}
    write_bytes_atomically(out / CACHE_FILE, pickle.dumps(entries))
    write_json_atomically(out / CACHE_SPLIT_FILE, tokens, indent=None)
    return out


def import_nuscenes(
    config: NuScenesImportConfig,
    out: str | Path,
    cache_out: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> NuScenesImport:
    """Convert a nuScenes version into a dataset at ``out`` (and GPT-Driver's cache at ``cache_out``)."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise GptDriverError(f"{out} already exists; pass --overwrite to replace it")
    result = load_nuscenes_frames(config, progress=progress)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in config.__dict__.items()}
    write_dataset(
        out,
        result.frames,
        source=SOURCE,
        config=settings,
        seed=config.seed,
        splits=result.splits,
        overwrite=overwrite,
        extra={"import": result.stats, **({} if config.maps else {"map": NO_MAP})},
    )
    if cache_out is not None:
        write_gptdriver_cache(cache_out, result.frames, result.splits)
    return result
