"""The files of the data flow: the dataset store (Parquet frames, a manifest, scene-level splits)
and the prediction files that hold one planner's plans for a split (:mod:`.predictions`)."""

from gptdriver.dataset.splits import assign_splits, even_spread, sample_scenes
from gptdriver.dataset.store import Dataset, describe, load_dataset, read_manifest, write_dataset

__all__ = [
    "Dataset",
    "assign_splits",
    "describe",
    "even_spread",
    "load_dataset",
    "read_manifest",
    "sample_scenes",
    "write_dataset",
]
