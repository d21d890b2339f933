"""Deterministic splits and subsets, always by scene so one scene never straddles two splits."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from typing import TypeVar

import numpy as np

from gptdriver.errors import GptDriverError

T = TypeVar("T")


def _scene_key(scene_id: str, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) for a scene: independent of order and platform."""
    digest = hashlib.sha256(f"{seed}:{scene_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def scene_rank(scene_ids: Iterable[str], seed: int = 0) -> list[str]:
    """The distinct scenes in a seeded pseudo-random order that does not depend on input order."""
    return sorted(set(scene_ids), key=lambda s: (_scene_key(s, seed), s))


def assign_splits(scene_ids: Iterable[str], val_fraction: float = 0.2, seed: int = 0) -> dict[str, list[str]]:
    """Split scenes into ``train`` and ``val``.

    The val share is exact up to rounding (the scenes with the smallest hash keys), and with at
    least two scenes both splits are non-empty.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise GptDriverError(f"val fraction must be in [0, 1), got {val_fraction}")
    scenes = sorted(set(scene_ids))
    ranked = scene_rank(scenes, seed)
    n_val = int(round(val_fraction * len(scenes)))
    if val_fraction > 0 and len(scenes) >= 2:
        n_val = min(max(n_val, 1), len(scenes) - 1)
    val = set(ranked[:n_val])
    return {"train": [s for s in scenes if s not in val], "val": [s for s in scenes if s in val]}


def sample_scenes(scene_ids: Sequence[str], fraction: float, seed: int = 0) -> list[str]:
    """A seeded subset of the scenes holding ``fraction`` of them (at least one)."""
    if not 0.0 < fraction <= 1.0:
        raise GptDriverError(f"fraction must be in (0, 1], got {fraction}")
    scenes = sorted(set(scene_ids))
    if not scenes:
        return []
    count = max(1, int(round(fraction * len(scenes))))
    chosen = np.random.default_rng(seed).choice(len(scenes), size=count, replace=False)
    return [scenes[i] for i in sorted(chosen)]


def even_spread(items: Sequence[T], count: int) -> list[T]:
    """``count`` items evenly spaced through ``items`` (all of them when there are no more).

    Frames are stored scene by scene, and consecutive frames are near duplicates, so the first N
    frames of a split are a few scenes of one kind; an even spread keeps every scene kind in.
    """
    if count < 1:
        raise GptDriverError(f"a sample needs at least one frame, got {count}")
    if count >= len(items):
        return list(items)
    step = len(items) / count
    return [items[int(i * step)] for i in range(count)]
