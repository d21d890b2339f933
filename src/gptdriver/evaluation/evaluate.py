"""Open-loop evaluation of one planner's plans on a set of frames.

:func:`evaluate_plans` is the one entry point (CLI, reports, experiments, demo). Rules:

* Frames without a complete 6-step human future are excluded (as VAD keeps only frames with all 6
  future key frames) and counted in ``excluded_incomplete_future``.
* A frame with no plan ("missing"), a failed plan or a malformed trajectory is **invalid**. Invalid
  frames are never dropped: the headline numbers fill them with a declared fallback, the
  constant-velocity plan ``v * t`` along the ego's velocity vector, and the same metrics on valid
  frames only are reported beside them, with the invalid share and the reasons.
* Collisions use the convention's object classes, the grid (cell-exact to VAD) or exact boxes, and
  exclude steps where the human trajectory itself collides (:mod:`.metrics`).
* Self-reflection: the share of frames whose plan records that reflection fired (the answer
  collided with a predicted object) and that it changed the plan (``reflection``); plans made
  without reflection record nothing, so both are 0 for them.
* ``snap_below_m``: the near-stop pitfall. A nearly stopped ego whose waypoints lie millimetres from
  the origin sits on a cell boundary, and 1 mm decides which cells its box covers, so it flickers in
  and out of collision. AD-MLP zeroes every coordinate below ~1e-2 m before scoring; pass
  ``snap_below_m=0.01`` to do the same (to the plans only). The default 0 is VAD's reference,
  which does not snap; the value used is written into every result.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from gptdriver.dataset.predictions import trajectory_problem
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.collision import CollisionMethod, trajectory_collisions
from gptdriver.evaluation.metrics import Convention, collision_by_horizon, l2_by_horizon
from gptdriver.frames.collision import object_steps
from gptdriver.frames.geometry import l2_per_step
from gptdriver.frames.plan import Plan, ReflectionCounts
from gptdriver.frames.types import FUTURE_STEPS, Command, Frame
from gptdriver.language.meta_action import meta_action

FALLBACK = "constant-velocity"
MISSING = "missing"


@dataclass(frozen=True)
class GroupMetrics:
    """Metrics of a set of frames: L2 in metres and collision in percent by horizon (1s/2s/3s/avg)."""

    frames: int
    invalid: int
    l2: dict[str, float | None]
    collision: dict[str, float | None]

    def to_dict(self) -> dict:
        return {"frames": self.frames, "invalid": self.invalid, "l2": dict(self.l2), "collision": dict(self.collision)}


@dataclass
class EvaluationResult:
    """The evaluation of one planner. ``to_dict()`` is what ``metrics.json`` holds.

    Headline metrics (``l2``, ``collision``, ``by_command``, ``by_meta_action``) cover every
    evaluated frame with invalid ones filled by the fallback; ``valid_only`` covers valid frames.
    Per-frame arrays, in the order of ``tokens``: ``valid`` (F,), ``l2_steps`` (F, 6) metres,
    ``collision_steps`` (F, 6) plan collisions after the human-collision exclusion,
    ``human_collision_steps`` (F, 6). reflection_fired, reflection_changed, reflection_later_contact:
    evaluated frames whose plan records that self-reflection fired, that it changed the plan, and that
    the plan it took still meets a predicted object, later (nothing checked was collision-free).
    """

    convention: Convention
    collision_method: CollisionMethod
    snap_below_m: float
    overall: GroupMetrics
    valid_only: GroupMetrics
    invalid_reasons: dict[str, int]
    excluded_incomplete_future: int
    unmatched_predictions: int
    by_command: dict[str, GroupMetrics]
    by_meta_action: dict[str, GroupMetrics] | None
    meta_action_note: str | None
    tokens: list[str] = field(repr=False)
    valid: np.ndarray = field(repr=False)
    l2_steps: np.ndarray = field(repr=False)
    collision_steps: np.ndarray = field(repr=False)
    human_collision_steps: np.ndarray = field(repr=False)
    reflection_fired: int = 0
    reflection_changed: int = 0
    reflection_later_contact: int = 0

    @property
    def frames(self) -> int:
        return self.overall.frames

    @property
    def invalid(self) -> int:
        return self.overall.invalid

    @property
    def invalid_share(self) -> float:
        return self.invalid / self.frames if self.frames else 0.0

    @property
    def l2(self) -> dict[str, float | None]:
        return self.overall.l2

    @property
    def collision(self) -> dict[str, float | None]:
        return self.overall.collision

    def to_dict(self) -> dict:
        return {
            "convention": self.convention.value,
            "collision_method": self.collision_method.value,
            "frames": self.frames,
            "invalid": self.invalid,
            "invalid_share": self.invalid_share,
            "invalid_reasons": dict(self.invalid_reasons),
            "fallback": FALLBACK,
            "units": {"l2": "m", "collision": "percent"},
            "l2": dict(self.l2),
            "collision": dict(self.collision),
            "valid_only": {
                "frames": self.valid_only.frames,
                "l2": dict(self.valid_only.l2),
                "collision": dict(self.valid_only.collision),
            },
            "by_command": {name: group.to_dict() for name, group in self.by_command.items()},
            "by_meta_action": None
            if self.by_meta_action is None
            else {name: group.to_dict() for name, group in self.by_meta_action.items()},
            "meta_action_note": self.meta_action_note,
            "excluded_incomplete_future": self.excluded_incomplete_future,
            "unmatched_predictions": self.unmatched_predictions,
            "snap_below_m": self.snap_below_m,
            "human_collision_frames": int(self.human_collision_steps.any(axis=1).sum()),
            "reflection": {
                "fired": self.reflection_fired,
                "changed": self.reflection_changed,
                "fired_share": self.reflection_fired / self.frames if self.frames else 0.0,
                "changed_share": self.reflection_changed / self.frames if self.frames else 0.0,
                "later_contact": self.reflection_later_contact,
            },
        }


def evaluate_plans(
    frames: Sequence[Frame],
    plans: Mapping[str, Plan],
    convention: Convention | str = Convention.UNIAD,
    collision: CollisionMethod | str = CollisionMethod.GRID,
    snap_below_m: float = 0.0,
) -> EvaluationResult:
    """Score ``plans`` (token -> Plan) on ``frames`` in one convention with one collision method."""
    try:
        convention = Convention(convention)
    except ValueError:
        raise GptDriverError(f"unknown convention {convention!r}; choose uniad, stp3 or any") from None
    try:
        method = CollisionMethod(collision)
    except ValueError:
        raise GptDriverError(f"unknown collision method {collision!r}; choose grid or exact") from None
    if not np.isfinite(snap_below_m) or snap_below_m < 0:
        raise GptDriverError(f"snap_below_m must be a non-negative number of metres, got {snap_below_m}")

    evaluated = [frame for frame in frames if np.all(frame.truth.future_mask)]
    known_tokens = {frame.token for frame in frames}
    n = len(evaluated)

    # Fill every frame with the fallback first, then overwrite with the valid plans.
    from gptdriver.planners.baselines import ConstantVelocityPlanner

    fallback = ConstantVelocityPlanner()
    trajectories = np.array(
        [plan.trajectory for plan in fallback.plan(fallback.observations(evaluated))], dtype=np.float64
    ).reshape(n, FUTURE_STEPS, 2)
    valid = np.zeros(n, dtype=bool)
    reasons: Counter[str] = Counter()
    reflections = ReflectionCounts.of(plan for frame in evaluated if (plan := plans.get(frame.token)) is not None)
    for index, frame in enumerate(evaluated):
        plan = plans.get(frame.token)
        if plan is None:
            reasons[MISSING] += 1
        elif plan.trajectory is None:
            reasons[plan.failure or "no trajectory"] += 1
        elif problem := trajectory_problem(plan.trajectory):
            reasons[f"malformed: {problem}"] += 1
        else:
            trajectories[index] = plan.trajectory
            valid[index] = True
    if snap_below_m > 0:
        trajectories = np.where(np.abs(trajectories) < snap_below_m, 0.0, trajectories)

    truth = np.array([frame.truth.future for frame in evaluated], dtype=np.float64).reshape(n, FUTURE_STEPS, 2)
    objects = object_steps(evaluated, convention.occupancy_classes)
    human_hits = trajectory_collisions(truth, objects, method)
    plan_hits = trajectory_collisions(trajectories, objects, method) & ~human_hits
    l2_steps = l2_per_step(trajectories, truth)

    def group(index: np.ndarray) -> GroupMetrics:
        return GroupMetrics(
            frames=int(index.size),
            invalid=int((~valid[index]).sum()),
            l2=l2_by_horizon(l2_steps[index], convention),
            collision=collision_by_horizon(plan_hits[index], convention),
        )

    commands = np.array([frame.command.value for frame in evaluated])
    by_command = {
        command.value: group(np.flatnonzero(commands == command.value))
        for command in Command
        if np.any(commands == command.value)
    }
    actions = [meta_action(frame) for frame in evaluated]  # of the human future
    action_array = np.array(actions)
    by_meta_action = {
        action: group(np.flatnonzero(action_array == action)) for action, _ in Counter(actions).most_common()
    }

    return EvaluationResult(
        convention=convention,
        collision_method=method,
        snap_below_m=float(snap_below_m),
        overall=group(np.arange(n)),
        valid_only=group(np.flatnonzero(valid)),
        invalid_reasons=dict(reasons.most_common()),
        excluded_incomplete_future=len(frames) - n,
        unmatched_predictions=sum(1 for token in plans if token not in known_tokens),
        by_command=by_command,
        by_meta_action=by_meta_action,
        meta_action_note=None,
        tokens=[frame.token for frame in evaluated],
        valid=valid,
        l2_steps=l2_steps,
        collision_steps=plan_hits,
        human_collision_steps=human_hits,
        reflection_fired=reflections.fired,
        reflection_changed=reflections.changed,
        reflection_later_contact=reflections.later_contact,
    )
