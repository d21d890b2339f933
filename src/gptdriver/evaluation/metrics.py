"""L2 and collision rate by horizon, in the three conventions nuScenes planning papers publish.

Per-step values come in as (F, 6) arrays, one row per frame and one column per future step
(0.5 s .. 3 s). "At k s" then means, per frame:

=========  ======================================  ============================================
           L2 (metres)                             collision
=========  ======================================  ============================================
uniad      the error at step 2k                    the step-2k collision
stp3       mean of the errors at steps 1..2k       mean of the step collisions over steps 1..2k
any        as stp3                                 1 if any step 1..2k collides (BEV-Planner)
=========  ======================================  ============================================

averaged over frames; ``avg`` is the mean of 1 s, 2 s and 3 s, collisions are percent. UniAD
counts vehicles only, ST-P3/VAD (and BEV-Planner, which builds on them) vehicles and pedestrians.

Steps where the human trajectory itself collides are excluded as the reference implementations
do: such a step never counts as a collision of the plan, and stays in the denominator.

All three use the same grid (VAD's rasterisation, :mod:`.occupancy`). UniAD's own code scores on
occupancy labels from its occupancy head's ground truth, drawn in a mirrored frame; GPT-Driver's
UniAD-convention numbers come from those labels, so they can differ from ours by single cells.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from gptdriver.frames.categories import ROAD_USERS, VEHICLES, OccupancyClass
from gptdriver.frames.types import FUTURE_STEPS

HORIZONS_S = (1, 2, 3)
HORIZON_KEYS = ("1s", "2s", "3s", "avg")


class Convention(str, Enum):
    UNIAD = "uniad"
    STP3 = "stp3"
    ANY = "any"

    @property
    def occupancy_classes(self) -> frozenset[OccupancyClass]:
        """The object classes this convention puts on the occupancy grid."""
        return VEHICLES if self is Convention.UNIAD else ROAD_USERS


def per_frame_by_horizon(values: np.ndarray, convention: Convention, reduce_any: bool) -> np.ndarray:
    """(F, 3): each frame's value at 1, 2 and 3 s under the convention."""
    columns: list[np.ndarray] = []
    for seconds in HORIZONS_S:
        steps = 2 * seconds
        if convention is Convention.UNIAD:
            columns.append(values[:, steps - 1])
        elif reduce_any:
            columns.append(np.any(values[:, :steps], axis=1))
        else:
            columns.append(values[:, :steps].mean(axis=1))
    return np.stack(columns, axis=1).astype(np.float64) if columns else np.zeros((len(values), 0))


def _summary(per_frame: np.ndarray, scale: float) -> dict[str, float | None]:
    if per_frame.shape[0] == 0:
        return {key: None for key in HORIZON_KEYS}
    means = per_frame.mean(axis=0) * scale
    return {"1s": float(means[0]), "2s": float(means[1]), "3s": float(means[2]), "avg": float(means.mean())}


def l2_by_horizon(errors: np.ndarray, convention: Convention | str) -> dict[str, float | None]:
    """Mean L2 (metres) at 1 s, 2 s, 3 s and their average, from per-step errors (F, 6).

    Every value is None when there are no frames.
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, FUTURE_STEPS)
    convention = Convention(convention)
    # BEV-Planner's "any" changes the collision rule only; its L2 is ST-P3's.
    return _summary(per_frame_by_horizon(errors, convention, reduce_any=False), 1.0)


def collision_by_horizon(collisions: np.ndarray, convention: Convention | str) -> dict[str, float | None]:
    """Collision rate (percent) at 1 s, 2 s, 3 s and their average, from per-step collisions (F, 6).

    ``collisions`` must already be False at steps where the human trajectory collides.
    """
    collisions = np.asarray(collisions, dtype=bool).reshape(-1, FUTURE_STEPS)
    convention = Convention(convention)
    return _summary(per_frame_by_horizon(collisions, convention, reduce_any=convention is Convention.ANY), 100.0)
