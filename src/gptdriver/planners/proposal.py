"""A learned proposal: a baseline planner's trajectory, handed to the language model as a tool.

Agent-Driver gives its language model the outputs of neural modules as text, and the model learns
to copy and correct them. Here the tool is a fitted baseline (the ego MLP or the context MLP).

A proposal the model trains with must be as good as the one it will see at test time, and no
better. A planner fitted on all train frames has seen their futures, so its proposals on them are
far closer than on val. The train frames therefore get *out-of-fold* proposals: their scenes are
dealt into K folds (K = 5), and each fold is planned by a planner fitted on the other K - 1. Frames
the tool has not seen (val, test, a new data set) are planned by the planner fitted on all the
train frames.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from gptdriver.dataset.splits import scene_rank
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Frame, Observation
from gptdriver.planners.base import Planner

PROPOSAL_FOLDS = 5


def scene_folds(scene_ids: Sequence[str], folds: int = PROPOSAL_FOLDS, seed: int = 0) -> np.ndarray:
    """(N,) int, the fold of each frame's scene, 0 .. folds - 1.

    Scenes are ranked by the split's seeded hash and dealt round-robin, so fold sizes (in scenes)
    differ by at most one and all frames of a scene share a fold.
    """
    scenes = sorted(set(scene_ids))
    if folds < 2:
        raise GptDriverError(f"out-of-fold proposals need 2 or more folds, got {folds}")
    if len(scenes) < folds:
        raise GptDriverError(f"out-of-fold proposals need at least {folds} train scenes, got {len(scenes)}")
    fold_of_scene = {scene: rank % folds for rank, scene in enumerate(scene_rank(scenes, seed))}
    return np.array([fold_of_scene[scene] for scene in scene_ids], dtype=np.int64)


PlannerFit = Callable[[Sequence[Frame]], Planner]  # frames -> a planner trained on them


def out_of_fold_trajectories(
    frames: Sequence[Frame], fit_planner: PlannerFit, folds: int = PROPOSAL_FOLDS, seed: int = 0
) -> np.ndarray:
    """(N, 6, 2) ego frame, x right, y forward, metres: each frame planned by a planner fitted on
    the other folds' frames. NaN where that planner failed on the frame."""
    fold = scene_folds([f.scene_id for f in frames], folds, seed)
    trajectories = np.full((len(frames), 6, 2), np.nan)
    for k in range(folds):
        inside = np.flatnonzero(fold == k)
        planner = fit_planner([f for f, held in zip(frames, fold == k) if not held])
        plans = planner.plan([frames[i].observation for i in inside])
        for i, plan in zip(inside, plans):
            if plan.trajectory is not None:
                trajectories[i] = plan.trajectory
    return trajectories


class ProposalTool:
    """What the prompt's proposal section reads: one (6, 2) trajectory per observation.

    planner: fitted on all train frames; it plans every frame the tool was not trained with.
    known: out-of-fold trajectories of the train frames by frame token (from
        :func:`out_of_fold_trajectories`); empty when the tool only plans (a loaded run).
    """

    def __init__(self, planner: Planner, known: dict[str, np.ndarray] | None = None):
        self.planner = planner
        self.known = known or {}

    @classmethod
    def fit(
        cls, frames: Sequence[Frame], fit_planner: PlannerFit, folds: int = PROPOSAL_FOLDS, seed: int = 0
    ) -> ProposalTool:
        """Fit the full planner and the train frames' out-of-fold proposals: in ``folds`` folds, or
        one per scene where there are fewer scenes (a few-shot fraction, a small data set)."""
        scenes = len({f.scene_id for f in frames})
        if scenes < 2:
            raise GptDriverError(
                f"a learned proposal needs 2 or more train scenes for its out-of-fold proposals, got {scenes}"
            )
        trajectories = out_of_fold_trajectories(frames, fit_planner, min(folds, scenes), seed)
        known = {f.token: t for f, t in zip(frames, trajectories) if np.isfinite(t).all()}
        return cls(fit_planner(frames), known)

    def proposal(self, observation: Observation) -> np.ndarray | None:
        """The (6, 2) proposal for one observation (what the prompt's proposal section reads)."""
        return self([observation])[0]

    def __call__(self, observations: Sequence[Observation]) -> list[np.ndarray | None]:
        """One (6, 2) proposal per observation, in order; None where the planner failed."""
        unknown = [o for o in observations if o.token not in self.known]
        planned = {o.token: p.trajectory for o, p in zip(unknown, self.planner.plan(unknown))} if unknown else {}
        return [self.known[o.token] if o.token in self.known else planned[o.token] for o in observations]
