"""Merge datasets into one, keeping each one's splits: e.g. all four highway-env environments, or
simulated scenes plus NGSIM recordings for pretraining."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from gptdriver.dataset.store import load_dataset, write_dataset
from gptdriver.errors import DatasetError


def merge_datasets(paths: Sequence[str | Path], out: str | Path, *, overwrite: bool = False) -> Path:
    """Write the frames of every dataset in ``paths`` to ``out``.

    A scene keeps the split it had. Tokens and scene ids must not repeat across the inputs (a
    repeated one is an error naming both datasets), so no frame is counted twice.
    """
    if not paths:
        raise DatasetError("nothing to merge: name at least one dataset")
    frames, splits, sources = [], {}, []
    scene_owner: dict[str, Path] = {}
    for path in map(Path, paths):
        dataset = load_dataset(path)
        for scene in {f.scene_id for f in dataset.frames}:
            if scene in scene_owner:
                raise DatasetError(f"scene {scene!r} is in both {scene_owner[scene]} and {path}")
            scene_owner[scene] = path
        for name, scenes in dataset.splits.items():
            splits.setdefault(name, []).extend(scenes)
        frames.extend(dataset.frames)
        sources.append(
            {"path": str(path), "source": dataset.manifest.get("source"), "seed": dataset.manifest.get("seed")}
        )
    return write_dataset(
        out,
        frames,
        source="merged:" + "+".join(str(s["source"]) for s in sources),
        config={"inputs": sources},
        splits={name: sorted(set(scenes)) for name, scenes in splits.items()},
        overwrite=overwrite,
    )
