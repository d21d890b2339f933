"""Seeds per frame, so what a source draws for a frame does not depend on the order or parallelism of the work."""

from __future__ import annotations

import hashlib

import numpy as np


def frame_rng(seed: int, token: str) -> np.random.Generator:
    """A generator for one frame, from the run's seed and the frame's token."""
    digest = hashlib.sha256(f"{seed}:{token}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "big"))
