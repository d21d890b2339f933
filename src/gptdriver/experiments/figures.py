"""Reasoning figures (the paper's Fig. 4) of a predictions file: one chosen frame, or the N most
telling ones.

:func:`interesting_frames` ranks the frames that have a plan and a complete human future into
kinds, and takes them in turn (one of each kind, then the next of each, ...), so a handful of
figures shows the range: the model's notable objects matched in the scene, turns, answers that did
not parse, plans that collide, and the largest errors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gptdriver.dataset import Dataset
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.experiments.common import file_name
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Command, Frame
from gptdriver.language.lookup import pick_frame
from gptdriver.reports.reasoning_figure import draw_reasoning_figure, notable_object_indices

KINDS = ("notable objects", "turn", "invalid output", "collision", "largest error")


@dataclass(frozen=True)
class FigurePick:
    frame: Frame
    plan: Plan
    reason: str


def interesting_frames(
    frames: Sequence[Frame], plans: Mapping[str, Plan], count: int, convention: str = "uniad"
) -> list[FigurePick]:
    """Up to ``count`` frames with a plan, one kind after another (see the module docstring)."""
    candidates = [f for f in frames if f.token in plans and np.all(f.truth.future_mask)]
    if not candidates or count < 1:
        return []
    result = evaluate_plans(candidates, plans, convention=convention)
    l2 = result.l2_steps.mean(axis=1)  # (F,) metres, in candidates' order
    collides = result.collision_steps.any(axis=1)
    notable = np.array([len(notable_object_indices(f, plans[f.token].notable_objects)) for f in candidates])
    lateral = np.array([abs(f.truth.future[-1, 0]) for f in candidates])
    turning = np.array([f.command is not Command.FORWARD for f in candidates])
    rankings = {
        # Most objects matched first; among those, the best plans (the reasoning at its clearest).
        "notable objects": [i for i in np.lexsort((l2, -notable)) if notable[i] > 0],
        "turn": [i for i in np.argsort(-lateral, kind="stable") if turning[i]],
        "invalid output": [i for i in range(len(candidates)) if not result.valid[i]],
        "collision": [i for i in np.argsort(-l2, kind="stable") if collides[i]],
        "largest error": [i for i in np.argsort(-l2, kind="stable") if result.valid[i]],
    }
    picked: list[FigurePick] = []
    taken: set[int] = set()
    queues = {kind: list(order) for kind, order in rankings.items()}
    while len(picked) < count and any(queues.values()):
        for kind in KINDS:
            queue = queues[kind]
            while queue and queue[0] in taken:
                queue.pop(0)
            if queue and len(picked) < count:
                index = int(queue.pop(0))
                taken.add(index)
                picked.append(FigurePick(candidates[index], plans[candidates[index].token], kind))
    return picked


def figure_note(frame: Frame, plan: Plan, reason: str | None = None) -> str:
    """The line under a figure's title: why it was picked, the plan's L2 at 3 s, validity."""
    parts = [reason] if reason else []
    if plan.trajectory is not None and np.all(frame.truth.future_mask):
        parts.append(f"L2 at 3 s {float(np.hypot(*(plan.trajectory[-1] - frame.truth.future[-1]))):.2f} m")
    elif plan.trajectory is None:
        parts.append(f"invalid: {plan.failure}")
    return ", ".join(parts)


def draw_one(
    dataset: Dataset, plans: Mapping[str, Plan], out: Path, *, token=None, index=None, split=None, source=""
) -> Path:
    """The figure of one frame (by token, or index in ``split``) into ``out`` (a .png, or a directory)."""
    frame = pick_frame(dataset, index=index, token=token, split=split)
    plan = plans.get(frame.token)
    if plan is None:
        sample = ", ".join(sorted(plans)[:3])
        raise GptDriverError(
            f"{source or 'the predictions'} hold no plan for frame {frame.token!r} "
            f"({len(plans)} plans{', e.g. ' + sample if sample else ''})"
        )
    path = out if out.suffix.lower() == ".png" else out / f"{file_name(frame.token)}.png"
    return draw_reasoning_figure(frame, plan, path, note=figure_note(frame, plan))


def draw_auto(
    dataset: Dataset, plans: Mapping[str, Plan], out: Path, count: int, *, split=None, source=""
) -> list[tuple[Path, FigurePick]]:
    """The figures of the ``count`` most telling frames, into the directory ``out``."""
    if count < 1:
        raise GptDriverError(f"--auto needs at least 1 figure, got {count}")
    if out.suffix.lower() == ".png":
        raise GptDriverError(f"--auto writes several figures: --out must be a directory, not {out}")
    picks = interesting_frames(dataset.split(split), plans, count)
    if not picks:
        raise GptDriverError(
            f"none of the {len(plans)} plans in {source or 'the predictions'} is for a frame of "
            f"{dataset.path} (split {split or 'all'}) with a complete human future"
        )
    written = []
    for rank, pick in enumerate(picks, 1):
        name = f"{rank:02d}-{file_name(pick.reason)}-{file_name(pick.frame.token)}.png"
        path = draw_reasoning_figure(
            pick.frame, pick.plan, out / name, note=figure_note(pick.frame, pick.plan, pick.reason)
        )
        written.append((path, pick))
    return written
