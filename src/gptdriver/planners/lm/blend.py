"""The proposal blend: how much of a run's learned proposal goes into each of its plans.

A run that reads a learned proposal (``train --proposal``) plans with (1 - share) x its answer +
share x the proposal its prompt showed (:class:`~gptdriver.planners.lm.planner.LanguageModelPlanner`,
docs/models.md). The share may follow the meta action the answer chose: the model knows some
manoeuvres better than its proposal does (it stops better than the MLP) and others worse.
``experiment proposal-blend`` fits such a table on a run's own train frames and saves it in the
run as :data:`BLEND_FILE`; the run then plans with it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gptdriver.errors import GptDriverError
from gptdriver.io import write_json_atomically

BLEND_FILE = "proposal_blend.json"
# The shares a fit chooses from, and the ladder self-reflection steps along: tenths.
SHARES = tuple(round(0.1 * step, 1) for step in range(11))

Share = Annotated[float, Field(ge=0.0, le=1.0)]


class ProposalBlend(BaseModel):
    """The proposal's share in a plan: ``by_meta_action`` for the meta actions it names, ``share``
    for every other answer (and for answers without a meta action)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    share: Share
    by_meta_action: dict[str, Share] = Field(default_factory=dict)

    def share_for(self, meta_action: str | None) -> float:
        return self.by_meta_action.get(meta_action or "", self.share)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / BLEND_FILE
        write_json_atomically(path, self.model_dump())
        return path

    @classmethod
    def load(cls, directory: str | Path) -> ProposalBlend | None:
        """The blend saved in ``directory``; None when it holds none. A damaged file is a one-line error."""
        path = Path(directory) / BLEND_FILE
        if not path.exists():
            return None
        try:
            return cls.model_validate(json.loads(path.read_text(encoding="utf-8")))
        except json.JSONDecodeError as error:
            raise GptDriverError(f"{path}: not JSON ({error.msg}, line {error.lineno})") from None
        except ValidationError as error:
            first = error.errors()[0]
            field = ".".join(str(part) for part in first["loc"]) or "the file"
            raise GptDriverError(f"{path}: {field}: {first['msg']}") from None


def mixed(answer: np.ndarray, proposal: np.ndarray, share: float) -> np.ndarray:
    """(6, 2) ``(1 - share) x answer + share x proposal``, both (6, 2) in the ego frame, metres."""
    return (1.0 - share) * np.asarray(answer, dtype=np.float64) + share * np.asarray(proposal, dtype=np.float64)


def fit_proposal_blend(errors: np.ndarray, meta_actions: Sequence[str | None], min_frames: int) -> ProposalBlend:
    """The blend whose shares score best on the frames behind ``errors``.

    errors: (F, len(SHARES)) each frame's error (avg L2, metres) when planned at each share.
    meta_actions: (F,) the meta action each frame's answer chose (None where it wrote none).
    min_frames: a meta action gets its own share only with at least this many frames; the others
    take the share best over all frames.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 2 or errors.shape[1] != len(SHARES) or errors.shape[0] != len(meta_actions):
        raise GptDriverError(
            f"a blend fit needs (frames, {len(SHARES)}) errors for {len(meta_actions)} frames, got {errors.shape}"
        )
    if not len(errors):
        raise GptDriverError("a blend fit needs at least one frame")
    if min_frames < 1:
        raise GptDriverError(f"min_frames must be at least 1, got {min_frames}")
    best = lambda rows: SHARES[int(np.argmin(errors[rows].mean(axis=0)))]  # noqa: E731 (first of equals: the smaller share)
    actions = np.array([action or "" for action in meta_actions], dtype=object)
    by_meta_action = {}
    for action in sorted(set(actions.tolist()) - {""}):
        rows = actions == action
        if rows.sum() >= min_frames:
            by_meta_action[action] = best(rows)
    return ProposalBlend(share=best(np.ones(len(errors), dtype=bool)), by_meta_action=by_meta_action)
