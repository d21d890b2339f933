"""The learned proposal: scenes dealt into folds, out-of-fold trajectories for the train frames
(never from a planner that saw the frame's scene), the full planner for every other frame."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_STEPS
from gptdriver.planners.base import Planner
from gptdriver.planners.proposal import ProposalTool, out_of_fold_trajectories, scene_folds
from gptdriver.testing import make_frame


def frames_of(scenes: int, per_scene: int = 3, prefix: str = "f"):
    rng = np.random.default_rng(scenes)
    return [
        make_frame(
            token=f"{prefix}{s}-{i}",
            scene_id=f"{prefix}-scene-{s}",
            speed=float(rng.uniform(1, 15)),
            future=np.column_stack([rng.normal(0, 1, FUTURE_STEPS), np.cumsum(rng.uniform(1, 8, FUTURE_STEPS))]),
        )
        for s in range(scenes)
        for i in range(per_scene)
    ]


class MemorisingPlanner(Planner):
    """Returns the logged future of the frames it was fitted on, zeros for the others, and fails
    on the tokens it is told to fail on: a planner whose in-sample answers are perfect."""

    name = "memorising"

    def __init__(self, fail: frozenset[str] = frozenset()):
        self.seen: dict[str, np.ndarray] = {}
        self.scenes: set[str] = set()
        self.fail = fail

    def fit(self, frames):
        self.seen = {f.token: f.truth.future.copy() for f in frames}
        self.scenes = {f.scene_id for f in frames}
        return self

    def plan(self, observations):
        return [
            Plan(o.token, None, failure="refused")
            if o.token in self.fail
            else Plan(o.token, self.seen.get(o.token, np.zeros((6, 2))))
            for o in observations
        ]


def test_folds_keep_scenes_whole_and_balanced_whatever_the_order():
    frames = frames_of(12)
    scenes = [f.scene_id for f in frames]
    fold = scene_folds(scenes, folds=5, seed=3)
    for scene in set(scenes):
        assert len(set(fold[[s == scene for s in scenes]])) == 1
    per_fold = [len({s for s, k in zip(scenes, fold) if k == j}) for j in range(5)]
    assert sorted(per_fold) == [2, 2, 2, 3, 3]
    shuffled = np.random.default_rng(0).permutation(len(scenes))
    again = scene_folds([scenes[i] for i in shuffled], folds=5, seed=3)
    np.testing.assert_array_equal(again, fold[shuffled])
    assert not np.array_equal(scene_folds(scenes, folds=5, seed=4), fold)


@pytest.mark.parametrize(("scenes", "folds", "message"), [(4, 5, "at least 5 train scenes"), (6, 1, "2 or more folds")])
def test_folds_refuse_too_few_scenes_or_folds(scenes, folds, message):
    with pytest.raises(GptDriverError, match=message):
        scene_folds([f.scene_id for f in frames_of(scenes)], folds=folds)


def test_out_of_fold_trajectories_never_come_from_a_planner_that_saw_the_scene():
    frames = frames_of(10)
    fitted: list[MemorisingPlanner] = []

    def fit_planner(train):
        fitted.append(MemorisingPlanner().fit(train))
        return fitted[-1]

    trajectories = out_of_fold_trajectories(frames, fit_planner, folds=5)
    assert len(fitted) == 5
    # a memorising planner answers its own training frames exactly: out of fold, none is answered so
    np.testing.assert_array_equal(trajectories, np.zeros((len(frames), 6, 2)))
    for planner in fitted:
        assert 6 <= len(planner.scenes) <= 8  # the four other folds' scenes


def test_a_failed_fold_plan_is_nan_and_the_tool_falls_back_to_the_full_planner():
    frames = frames_of(5)
    failing = frozenset({frames[0].token})
    tool = ProposalTool.fit(frames, lambda train: MemorisingPlanner(fail=failing).fit(train), folds=5)
    assert frames[0].token not in tool.known
    assert all(np.array_equal(tool.known[f.token], np.zeros((6, 2))) for f in frames[1:])
    proposals = tool([f.observation for f in frames[:3]])
    assert proposals[0] is None  # the full planner fails on it too, and says so
    np.testing.assert_array_equal(proposals[1], np.zeros((6, 2)))


def test_frames_the_tool_never_trained_with_get_the_full_planners_answer():
    frames = frames_of(5)
    tool = ProposalTool.fit(frames, lambda train: MemorisingPlanner().fit(train), folds=5)
    # the full planner memorised every train frame; the tool still hands out the out-of-fold answer
    assert tool.planner.seen.keys() == {f.token for f in frames}
    new = frames_of(2, prefix="new")
    answers = tool([frames[4].observation, new[0].observation])
    np.testing.assert_array_equal(answers[0], np.zeros((6, 2)))
    np.testing.assert_array_equal(answers[1], np.zeros((6, 2)))
    loaded = ProposalTool(tool.planner)
    np.testing.assert_array_equal(loaded([frames[4].observation])[0], frames[4].truth.future)


def test_fewer_scenes_than_folds_give_one_fold_a_scene_and_one_scene_is_refused():
    """A few-shot fraction may hold 3 train scenes: each is planned by the planner fitted on the
    other two, never by one that saw it."""
    frames = frames_of(3)
    fitted: list[MemorisingPlanner] = []

    def fit_planner(train):
        fitted.append(MemorisingPlanner().fit(train))
        return fitted[-1]

    tool = ProposalTool.fit(frames, fit_planner, folds=5)
    assert len(fitted) == 3 + 1  # a planner per held-out scene, and the full one
    assert all(len(planner.scenes) == 2 for planner in fitted[:3])
    assert all(np.array_equal(tool.known[f.token], np.zeros((6, 2))) for f in frames)
    with pytest.raises(GptDriverError, match="2 or more train scenes"):
        ProposalTool.fit(frames_of(1), fit_planner)
