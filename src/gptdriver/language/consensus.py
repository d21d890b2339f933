"""One answer from several sampled answers to the same prompt: their median trajectory.

A language model writes each coordinate as a few tokens, and greedy decoding takes the most
likely token at each step: a mode, digit by digit, where L2 rewards the middle of the model's
belief. Sampling the trajectory K times and taking the coordinate-wise median of the samples
estimates that middle; the median, unlike the mean, ignores the odd sample that went for another
integer. The samples share their reasoning (it was written once, greedily), so the answer keeps the
first sample's text and only its trajectory is replaced.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gptdriver.language import formatting
from gptdriver.language.parser import parse_output
from gptdriver.language.reasoning import TRAJECTORY_HEADER


def median_trajectory(trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """(6, 2) coordinate-wise median of K (6, 2) trajectories, same frame and units."""
    return np.median(np.stack([np.asarray(t, dtype=np.float64) for t in trajectories]), axis=0)


def median_answer(texts: Sequence[str]) -> str:
    """The first answer's reasoning, then ``Trajectory:`` and the median of the trajectories that
    parse. With none that parses, the first answer as it is (so the
    planner reports its failure)."""
    trajectories = [parsed.trajectory for parsed in map(parse_output, texts) if parsed.trajectory is not None]
    if not trajectories:
        return texts[0]
    trajectory = formatting.point_list(median_trajectory(trajectories))
    reasoning, header, _ = texts[0].rpartition(TRAJECTORY_HEADER)
    return f"{reasoning}{TRAJECTORY_HEADER}\n{trajectory}" if header else trajectory  # trajectory-only answers
