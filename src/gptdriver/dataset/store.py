"""The dataset store: a directory of frames in Parquet, a manifest and named splits.

Layout::

    DIR/
      frames.parquet   one row per frame (see gptdriver.dataset.schema)
      manifest.json    source, config, seed, counts, schema version, the command that made it
      splits.json      {"train": [scene ids], "val": [scene ids]}

Writes go to a temporary sibling directory that is renamed into place at the end, so an
interrupted write never leaves a directory that looks like a complete dataset.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field, RootModel

from gptdriver import __version__
from gptdriver.dataset.schema import READABLE_SCHEMA_VERSIONS, SCHEMA_VERSION, frames_to_table, table_to_frames
from gptdriver.dataset.splits import assign_splits
from gptdriver.errors import DatasetError, GptDriverWarning
from gptdriver.frames.types import Frame
from gptdriver.partials import partial_prefix, sweep_stale_partials
from gptdriver.safejson import read as read_json
from gptdriver.safejson import validated

FRAMES_FILE = "frames.parquet"
MANIFEST_FILE = "manifest.json"
SPLITS_FILE = "splits.json"
# Rows decoded at a time, and the row groups a dataset is written in: a Parquet file is
# decompressed a batch at a time, so reading some rows holds them and one batch, not the whole file.
_READ_BATCH_ROWS = 1024


class _ManifestCounts(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")
    frames: Annotated[int, Field(ge=0)] | None = None


class _Manifest(BaseModel):
    """The fields of ``manifest.json`` that gptdriver reads back (others are kept as written)."""

    model_config = ConfigDict(strict=True, extra="allow")
    schema_version: int
    source: str | None = None
    seed: int | None = None
    counts: _ManifestCounts | None = None


class _Splits(RootModel[dict[str, list[Annotated[str, Field(min_length=1)]]]]):
    """``splits.json``: split name -> scene ids."""

    model_config = ConfigDict(strict=True)


@dataclass
class Dataset:
    """A dataset directory: its manifest, the scene ids of each split, and its frames, read from
    the Parquet file when first asked for. A split reads only its own rows, and :meth:`read` only the
    rows asked for, so planning a sample of a large corpus holds that sample alone in memory.

    scene_ids: the scene of every frame, in file order.
    """

    path: Path
    manifest: dict
    splits: dict[str, list[str]]
    scene_ids: list[str]
    _read: dict[str | None, list[Frame]] = field(default_factory=dict, repr=False)  # None: all frames

    @property
    def frames(self) -> list[Frame]:
        """All frames in file order."""
        if None not in self._read:
            self._read[None] = read_frames(self.path / FRAMES_FILE)
        return self._read[None]

    def rows(self, name: str | None) -> list[int]:
        """The row numbers of one split's frames (all frames for None or ``all``), in file order."""
        if name in (None, "all"):
            return list(range(len(self.scene_ids)))
        if name not in self.splits:
            raise DatasetError(f"{self.path}: no split {name!r}; it has {sorted(self.splits)} (or 'all')")
        scenes = set(self.splits[name])
        return [row for row, scene in enumerate(self.scene_ids) if scene in scenes]

    def split(self, name: str | None) -> list[Frame]:
        """The frames of one split (all frames for None or ``all``), in file order."""
        if name in (None, "all"):
            return list(self.frames)
        if name not in self._read:
            rows = self.rows(name)
            every = self._read.get(None)
            self._read[name] = [every[row] for row in rows] if every is not None else self.read(rows)
        return list(self._read[name])

    def read(self, rows: Sequence[int]) -> list[Frame]:
        """The frames at these row numbers (from :meth:`rows`), in file order, read now and not kept."""
        return read_frames(self.path / FRAMES_FILE, rows)


def describe(frames: Sequence[Frame], splits: dict[str, list[str]]) -> dict:
    """Counts for the manifest and ``gptdriver info``."""
    split_of = {scene: name for name, scenes in splits.items() for scene in scenes}
    return {
        "frames": len(frames),
        "scenes": len({f.scene_id for f in frames}),
        "splits": {name: sum(1 for f in frames if split_of.get(f.scene_id) == name) for name in splits},
        "commands": {c: n for c, n in sorted(Counter(f.command.value for f in frames).items())},
        "sources": dict(sorted(Counter(f.source for f in frames).items())),
        "categories": dict(sorted(Counter(c for f in frames for c in f.objects.categories).items())),
        "ego_crashes": sum(1 for f in frames if f.truth.ego_crashed),
        "frames_with_map": sum(1 for f in frames if f.observation.road_map is not None),
        "map_skipped_lanes": sum(f.observation.road_map.skipped_lanes for f in frames if f.observation.road_map),
        "map_route_dead_ends": sum(
            1 for f in frames if f.observation.road_map and f.observation.road_map.route_dead_end
        ),
    }


def write_dataset(
    path: str | Path,
    frames: Sequence[Frame],
    *,
    source: str,
    config: dict | None = None,
    seed: int | None = None,
    splits: dict[str, list[str]] | None = None,
    val_fraction: float = 0.2,
    overwrite: bool = False,
    extra: dict | None = None,
) -> Path:
    """Write frames as a dataset directory, atomically. Returns the path.

    Without ``splits``, scenes are split deterministically (by ``seed``) with ``val_fraction`` in val.
    Tokens must be unique.
    """
    path = Path(path)
    tokens = Counter(f.token for f in frames)
    repeated = [t for t, n in tokens.items() if n > 1]
    if repeated:
        raise DatasetError(f"{path}: frame tokens must be unique; repeated: {repeated[:5]}")
    if path.exists() and not overwrite:
        raise DatasetError(f"{path} already exists; pass --overwrite to replace it")
    sweep_stale_partials(path)
    if splits is None:
        splits = assign_splits((f.scene_id for f in frames), val_fraction=val_fraction, seed=seed or 0)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "gptdriver_version": __version__,
        "source": source,
        "config": config or {},
        "seed": seed,
        "counts": describe(frames, splits),
        "command": " ".join(["gptdriver", *sys.argv[1:]]) if Path(sys.argv[0]).name == "gptdriver" else None,
        **(extra or {}),
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=partial_prefix(path), dir=path.parent))
    except OSError as exc:
        raise DatasetError(f"cannot write to {path.parent}: {exc.strerror or exc}") from None
    try:
        pq.write_table(
            frames_to_table(frames), staging / FRAMES_FILE, compression="zstd", row_group_size=_READ_BATCH_ROWS
        )
        (staging / SPLITS_FILE).write_text(json.dumps(splits, indent=1) + "\n")
        # The manifest goes last: a directory without one is never taken for a dataset.
        (staging / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
        if path.exists():
            retired = path.with_name(f".{path.name}.old-{os.getpid()}")
            path.rename(retired)
            staging.rename(path)
            shutil.rmtree(retired)
        else:
            staging.rename(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


def read_manifest(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such dataset directory")
    manifest_path = path / MANIFEST_FILE
    if not manifest_path.exists():
        raise DatasetError(f"{path}: no {MANIFEST_FILE}; not a dataset, or its write did not finish")
    manifest = read_json(manifest_path, "manifest", error=DatasetError)
    if not isinstance(manifest, dict):
        raise DatasetError(f"{manifest_path}: expected a JSON object, found {type(manifest).__name__}")
    version = manifest.get("schema_version")
    if version not in READABLE_SCHEMA_VERSIONS:
        readable = ", ".join(map(str, READABLE_SCHEMA_VERSIONS))
        raise DatasetError(f"{manifest_path}: schema version {version!r}, this gptdriver reads {readable}")
    validated(_Manifest, manifest, str(manifest_path), error=DatasetError)
    return manifest


def read_splits(path: str | Path, scene_ids: Sequence[str]) -> dict[str, list[str]]:
    """``splits.json`` of the dataset at ``path``, checked against its frames' scene ids. A scene the file
    names that has no frame (then some frames may silently be in no split: it says how many), or a
    scene in two splits, is a warning."""
    splits_path = Path(path) / SPLITS_FILE
    raw = read_json(splits_path, "splits file", error=DatasetError)
    splits = validated(_Splits, raw, str(splits_path), error=DatasetError).root
    scenes = set(scene_ids)
    split_of: dict[str, str] = {}
    names_missing_scenes = False
    for name, ids in splits.items():
        unknown = sorted(set(ids) - scenes)
        if unknown:
            names_missing_scenes = True
            _warn(f"{splits_path}: split {name!r} names {len(unknown)} scenes that have no frames, e.g. {unknown[0]!r}")
        for scene in sorted(set(ids) & scenes):
            if split_of.setdefault(scene, name) != name:
                _warn(f"{splits_path}: scene {scene!r} is in both split {split_of[scene]!r} and {name!r}")
    in_no_split = sum(1 for scene in scene_ids if scene not in split_of)
    if names_missing_scenes and in_no_split:
        _warn(f"{splits_path}: {in_no_split} frames are in no split")
    return splits


def _warn(message: str) -> None:
    warnings.warn(GptDriverWarning(message), stacklevel=3)


def load_dataset(path: str | Path) -> Dataset:
    """Open a dataset directory written by :func:`write_dataset`: the manifest, the splits and the
    frames' scene ids are read and checked now, the frames themselves when asked for."""
    path = Path(path)
    manifest = read_manifest(path)
    frames_path = path / FRAMES_FILE
    try:
        table_to_frames(_empty_table(frames_path), where=str(frames_path))  # the columns and their types, now
        # ParquetFile, not pq.read_table: that goes through pyarrow.dataset, which imports pandas.
        scene_ids = pq.ParquetFile(frames_path).read(columns=["scene_id"]).column("scene_id").to_pylist()
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"{frames_path}: unreadable or truncated Parquet ({exc})") from None
    if None in scene_ids:
        raise DatasetError(f"{frames_path}: column 'scene_id' has missing rows")
    splits = read_splits(path, scene_ids)
    expected = (manifest.get("counts") or {}).get("frames")
    if expected is not None and expected != len(scene_ids):
        raise DatasetError(f"{frames_path}: {len(scene_ids)} frames, the manifest says {expected}")
    return Dataset(path=path, manifest=manifest, splits=splits, scene_ids=scene_ids)


def read_frames(frames_path: Path, rows: Sequence[int] | None = None) -> list[Frame]:
    """The frames of a dataset's Parquet file, in file order; only those at row numbers ``rows`` if given."""
    wanted = None if rows is None else np.unique(np.asarray(rows, dtype=np.int64))
    try:
        batches, start = [], 0
        for batch in pq.ParquetFile(frames_path).iter_batches(batch_size=_READ_BATCH_ROWS):
            if wanted is None:
                batches.append(batch)
            else:
                local = wanted[(wanted >= start) & (wanted < start + batch.num_rows)] - start
                if local.size:
                    # the indices from their buffer: pa.array imports pandas (see schema._numpy)
                    indices = pa.Array.from_buffers(pa.int64(), local.size, [None, pa.py_buffer(local)])
                    batches.append(batch.take(indices))
            start += batch.num_rows
        if wanted is not None and wanted.size and (wanted[0] < 0 or wanted[-1] >= start):
            raise DatasetError(f"{frames_path}: rows {wanted[0]} to {wanted[-1]} asked for, it has {start}")
        table = pa.Table.from_batches(batches) if batches else _empty_table(frames_path)
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"{frames_path}: unreadable or truncated Parquet ({exc})") from None
    frames = table_to_frames(table, where=str(frames_path))
    del batches, table
    # The decompression buffers stay in arrow's pool unless handed back.
    pa.default_memory_pool().release_unused()
    return frames


def _empty_table(frames_path: Path) -> pa.Table:
    """A table with the file's columns and no rows (``Schema.empty_table`` imports pandas)."""
    return pa.Table.from_batches([], schema=pq.read_schema(frames_path))
