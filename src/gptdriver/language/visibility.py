"""Which perceived objects the prompt mentions (and the labeler considers).

GPT-Driver's rules, over the current position and every known predicted position:

* an object that stays behind the ego (y <= 0 now and at every predicted step) is left out;
* an object with any coordinate beyond the perception range (|x| or |y| > 20 m by default, a
  square, not a circle) now or at any predicted step is left out, to keep prompts short.

Unknown predicted steps (mask False) are ignored. GPT-Driver's cache stores zero offsets there, so
its positions repeat the last known one and ignoring them changes nothing for cache frames, while
sources that fill unknown steps with anything else are not misjudged.
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.types import PerceivedObjects


def object_paths(objects: PerceivedObjects) -> tuple[np.ndarray, np.ndarray]:
    """The current and predicted positions together.

    Returns (N, 7, 2) positions at 0, 0.5, .., 3 s (ego frame, metres) and their (N, 7) known-mask
    (the current position is always known).
    """
    n = len(objects)
    positions = np.concatenate([objects.boxes[:, None, :2], objects.predicted_future], axis=1)
    known = np.concatenate([np.ones((n, 1), dtype=bool), objects.predicted_mask], axis=1)
    return positions, known


def prompt_object_mask(objects: PerceivedObjects, perception_range_m: float) -> np.ndarray:
    """(N,) True for the objects the prompt lists, in their original order."""
    positions, known = object_paths(objects)
    always_behind = np.all((positions[..., 1] <= 0) | ~known, axis=1)
    beyond_range = np.any((np.abs(positions) > perception_range_m).any(axis=-1) & known, axis=1)
    return ~always_behind & ~beyond_range
