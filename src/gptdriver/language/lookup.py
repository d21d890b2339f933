"""Picking one frame of a dataset by position or token, for the inspection commands."""

from __future__ import annotations

from gptdriver.dataset import Dataset
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Frame


def pick_frame(dataset: Dataset, index: int | None = None, token: str | None = None, split: str | None = None) -> Frame:
    """The frame at ``index`` of a split (all frames by default), or the frame with ``token``."""
    if (index is None) == (token is None):
        raise GptDriverError("give exactly one of --index or --token")
    frames = dataset.split(split)
    where = f"{dataset.path} (split {split or 'all'})"
    if token is not None:
        for frame in frames:
            if frame.token == token:
                return frame
        raise GptDriverError(f"{where}: no frame with token {token!r}")
    assert index is not None  # exactly one of the two, checked above
    if not frames:
        raise GptDriverError(f"{where}: no frames")
    if not 0 <= index < len(frames):
        raise GptDriverError(f"{where}: index {index} out of range; it has {len(frames)} frames (0..{len(frames) - 1})")
    return frames[index]
