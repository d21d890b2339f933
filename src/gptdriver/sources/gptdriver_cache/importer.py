"""Import GPT-Driver's cached nuScenes frames (``cached_nuscenes_info.pkl`` + ``split.json``).

The pickle maps each nuScenes sample token to a dict of arrays (layout in
``docs/real-data.md``, GPT-Driver's cache); each entry becomes one Frame through
:func:`.convert.frame_from_cache_entry` (box sizes reordered, VAD's stored
yaw turned into our heading, no future yaw so future headings repeat the current one). The
category names (``vehicle.car``, ``human.pedestrian.adult`` or VAD's short ``car``, ``pedestrian``)
decide each object's occupancy class for the collision metrics.

Scenes: the cache records no scene, so by default each token is its own scene and the dataset's
splits list tokens exactly as ``split.json`` does. With a scene map (a JSON ``{token: scene}``,
e.g. from the nuScenes devkit's ``sample -> scene`` table) frames are grouped by scene and a scene
must lie in one split. Tokens in the pickle that ``split.json`` does not name are not imported.

Pickles are read with :func:`gptdriver.io.load_pickle`, which only rebuilds numpy arrays and
plain containers, so a hostile file cannot run code.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from gptdriver.errors import DatasetError, GptDriverError
from gptdriver.io import load_pickle
from gptdriver.safejson import read as read_json
from gptdriver.sources.gptdriver_cache.convert import frame_from_cache_entry

SOURCE_NAME = "gptdriver-cache"


def read_split_file(path: str | Path) -> dict[str, list[str]]:
    """``{"train": [tokens], "val": [tokens], ...}``; a token may belong to one split only."""
    path = Path(path)
    splits = read_json(path, "split file")
    if not isinstance(splits, dict) or not splits:
        raise GptDriverError(f'{path}: expected an object of split name -> list of tokens, like {{"val": [...]}}')
    seen: dict[str, str] = {}
    for name, tokens in splits.items():
        if not isinstance(tokens, list) or not all(isinstance(t, str) and t for t in tokens):
            raise GptDriverError(f"{path}: split {name!r} must be a list of token strings")
        for token in tokens:
            if token in seen:
                where = "twice in" if seen[token] == name else f"in both {seen[token]!r} and"
                raise GptDriverError(f"{path}: token {token!r} is listed {where} split {name!r}")
            seen[token] = name
    return splits


@dataclass
class CacheImportSummary:
    path: Path
    frames: int
    split_frames: dict[str, int]
    scenes: int
    not_in_split: int = 0
    notes: list[str] = field(default_factory=list)


NO_MAP = "none: GPT-Driver's cache holds no map"


def import_gptdriver_cache(
    pkl: str | Path,
    split_file: str | Path,
    out: str | Path,
    *,
    scene_map: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> CacheImportSummary:
    """Convert GPT-Driver's cache into a gptdriver dataset at ``out``, keeping ``split.json``'s splits."""
    from gptdriver.dataset import write_dataset

    pkl, split_file, out = Path(pkl), Path(split_file), Path(out)
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} already exists; pass --overwrite to replace it")
    splits = read_split_file(split_file)
    cache = load_pickle(pkl, "GPT-Driver cache pickle")
    if not isinstance(cache, Mapping):
        raise GptDriverError(f"{pkl}: expected a dict of sample token -> frame dict, got {type(cache).__name__}")
    split_of = {token: name for name, tokens in splits.items() for token in tokens}
    missing = [token for token in split_of if token not in cache]
    if missing:
        raise GptDriverError(
            f"{split_file}: {len(missing)} tokens are not in {pkl}, e.g. {', '.join(repr(t) for t in missing[:3])}"
        )
    scenes = _scene_of(scene_map, split_of) if scene_map is not None else {token: token for token in split_of}

    tokens = list(split_of)  # split.json's order
    frames = []
    iterator = tokens
    if progress:
        from rich.progress import track

        iterator = track(tokens, description="converting cache entries", transient=True)
    for token in iterator:
        entry = cache[token]
        if not isinstance(entry, Mapping):
            raise GptDriverError(
                f"{pkl}: frame {token!r}: entry is a {type(entry).__name__}, expected a dict of arrays"
            )
        frames.append(frame_from_cache_entry(token, entry, scene_id=scenes[token], source=SOURCE_NAME))

    scene_splits: dict[str, list[str]] = {name: [] for name in splits}
    for token in tokens:
        scene_splits[split_of[token]].append(scenes[token])
    scene_splits = {name: sorted(set(ids)) for name, ids in scene_splits.items()}
    path = write_dataset(
        out,
        frames,
        source=SOURCE_NAME,
        config={"pkl": str(pkl), "split": str(split_file), "scene_map": None if scene_map is None else str(scene_map)},
        splits=scene_splits,
        overwrite=overwrite,
        extra={"map": NO_MAP},
    )
    not_in_split = sum(1 for token in cache if token not in split_of)
    notes = []
    if not_in_split:
        notes.append(f"{not_in_split} tokens of the pickle are in no split and were not imported")
    if scene_map is None:
        notes.append("no scene map: each token is its own scene")
    return CacheImportSummary(
        path=path,
        frames=len(frames),
        split_frames={name: len(tokens_) for name, tokens_ in splits.items()},
        scenes=len(set(scenes.values())),
        not_in_split=not_in_split,
        notes=notes,
    )


def _scene_of(scene_map: str | Path, split_of: dict[str, str]) -> dict[str, str]:
    """Token -> scene from a JSON map; every imported token needs one and a scene keeps to one split."""
    scene_map = Path(scene_map)
    mapping = read_json(scene_map, "scene map")
    if not isinstance(mapping, dict) or not all(isinstance(v, str) and v for v in mapping.values()):
        raise GptDriverError(f"{scene_map}: expected an object of token -> scene name")
    unmapped = [token for token in split_of if token not in mapping]
    if unmapped:
        raise GptDriverError(
            f"{scene_map}: {len(unmapped)} tokens have no scene, e.g. {', '.join(repr(t) for t in unmapped[:3])}"
        )
    split_of_scene: dict[str, str] = {}
    for token, split in split_of.items():
        scene = mapping[token]
        other = split_of_scene.setdefault(scene, split)
        if other != split:
            raise GptDriverError(
                f"{scene_map}: scene {scene!r} has frames in both {other!r} and {split!r} (token {token!r})"
            )
    return {token: mapping[token] for token in split_of}
