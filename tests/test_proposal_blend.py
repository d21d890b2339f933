"""The proposal blend by meta action (issue 22): the fit, its file, the planner applying it, a run
loading it, and `experiment proposal-blend` fitting it on a run's own train frames."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.errors import GptDriverError
from gptdriver.experiments.proposal_blend import ANSWERS_FILE, STUDY_FILE, fit_run_blend
from gptdriver.language import formatting
from gptdriver.language.chat import Completion
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.lm.blend import BLEND_FILE, SHARES, ProposalBlend, fit_proposal_blend
from gptdriver.planners.lm.decoding import DEFAULT_PROPOSAL_BLEND, DecodingConfig
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.lm.training import NO_PROPOSAL, train_language_model
from gptdriver.planners.spec import load_language_planner
from gptdriver.testing import make_frame
from lm_support import TINY_TRAINING, write_varied_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores


def errors_lowest_at(share: float, frames: int) -> np.ndarray:
    """(frames, 11) errors whose mean is lowest at ``share``: the squared distance from it, plus a frame offset
    (so a mix of such frames is best at their frames' mean share)."""
    return (np.array(SHARES) - share)[None, :] ** 2 + np.arange(frames)[:, None]


def test_the_fit_keeps_the_best_share_overall_and_for_each_meta_action_with_enough_frames():
    errors = np.vstack([errors_lowest_at(0.8, 40), errors_lowest_at(0.0, 10), errors_lowest_at(0.3, 2)])
    actions = ["MOVE FORWARD"] * 30 + [None] * 10 + ["STOP"] * 10 + ["TURN LEFT"] * 2
    blend = fit_proposal_blend(errors, actions, min_frames=5)
    assert blend.by_meta_action == {"MOVE FORWARD": 0.8, "STOP": 0.0}  # TURN LEFT has 2 frames: too few
    overall = SHARES[int(np.argmin(errors.mean(axis=0)))]
    assert blend.share == overall == 0.6  # the share of all frames, rare actions' included: (0.8 x 40 + 0.3 x 2) / 52
    assert (
        blend.share_for("STOP") == 0.0 and blend.share_for("TURN LEFT") == overall and blend.share_for(None) == overall
    )
    assert fit_proposal_blend(errors, actions, min_frames=50).by_meta_action == {}
    with pytest.raises(GptDriverError, match=r"\(frames, 11\) errors for 3 frames"):
        fit_proposal_blend(errors[:, :5], actions[:3], min_frames=1)
    with pytest.raises(GptDriverError, match="min_frames"):
        fit_proposal_blend(errors, actions, min_frames=0)


def test_a_blend_file_round_trips_and_a_damaged_one_is_a_one_line_error(tmp_path):
    assert ProposalBlend.load(tmp_path) is None
    blend = ProposalBlend(share=0.8, by_meta_action={"STOP": 0.0})
    assert blend.save(tmp_path) == tmp_path / BLEND_FILE and ProposalBlend.load(tmp_path) == blend
    (tmp_path / BLEND_FILE).write_text('{"share": 0.8, "by_meta_action": {"STOP": 1.5}}')
    with pytest.raises(GptDriverError, match=rf"{BLEND_FILE}: by_meta_action.STOP: .*less than or equal to 1"):
        ProposalBlend.load(tmp_path)
    (tmp_path / BLEND_FILE).write_text('{"share": 0.8,')
    with pytest.raises(GptDriverError, match=rf"{BLEND_FILE}: not JSON"):
        ProposalBlend.load(tmp_path)
    (tmp_path / BLEND_FILE).write_text('{"shares": 0.8}')
    with pytest.raises(GptDriverError, match="share: Field required"):
        ProposalBlend.load(tmp_path)


class MetaActionBackend:
    """Answers each frame with its human future, under the meta action its token names."""

    name = "meta-actions"

    def __init__(self, frames, actions):
        self.frames = {PromptEncoder().user_message(f.observation): f for f in frames}
        self.actions = actions

    def complete(self, prompts, *, reasoning=True):
        out = []
        for prompt in prompts:
            frame = self.frames[prompt.user]
            text = f"Meta Action: {self.actions[frame.token]}\nTrajectory:\n{formatting.point_list(frame.truth.future)}"
            out.append(Completion(text, 10, 20, 0.1))
        return out


def test_the_planner_blends_each_answer_at_its_meta_actions_share():
    frames = [make_frame(token=f"t{i}", speed=3.0 + i) for i in range(3)]
    actions = {"t0": "STOP", "t1": "MOVE FORWARD", "t2": "TURN LEFT"}
    offset = np.array([[1.0, -2.0]] * 6)
    proposal = {f.token: f.truth.future + offset for f in frames}
    blend = ProposalBlend(share=0.5, by_meta_action={"STOP": 0.0, "MOVE FORWARD": 0.8})
    planner = LanguageModelPlanner(
        MetaActionBackend(frames, actions),
        reflection=False,
        candidate_sources={"proposal": lambda observation: proposal[observation.token]},
        proposal_blend=blend,
    )
    plans = planner.plan([f.observation for f in frames])
    answers = [np.round(f.truth.future, 2) for f in frames]
    for plan, answer, share in zip(plans, answers, (0.0, 0.8, 0.5)):  # TURN LEFT: the overall share
        np.testing.assert_allclose(plan.trajectory, (1 - share) * answer + share * proposal[plan.token])
    # A share off the tenths is taken as it is where its path is clear (reflection on, nothing around).
    (plan,) = replace_blend(planner, 0.25).plan([frames[2].observation])
    np.testing.assert_allclose(plan.trajectory, 0.75 * answers[2] + 0.25 * proposal["t2"])


def replace_blend(planner: LanguageModelPlanner, share: float) -> LanguageModelPlanner:
    return LanguageModelPlanner(
        planner.backend, reflection=True, candidate_sources=planner.candidate_sources, proposal_blend=share
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run that reads an ego-MLP proposal, and the dataset it trained on."""
    root = tmp_path_factory.mktemp("blend")
    data = write_varied_dataset(root / "data", count=40, scenes=10)
    config = replace(TINY_TRAINING, max_steps=2, evaluations=1, proposal="ego-mlp")
    return train_language_model(data, root / "run", config).run_dir, data


def test_a_run_plans_with_the_blend_it_saved_and_a_given_share_overrides_it(run, tmp_path, capsys):
    run_dir, data = run
    assert load_language_planner(run_dir).proposal_blend == ProposalBlend(share=DEFAULT_PROPOSAL_BLEND)
    saved = ProposalBlend(share=0.6, by_meta_action={"STOP": 0.1})
    saved.save(run_dir)
    try:
        assert load_language_planner(run_dir).proposal_blend == saved
        given = load_language_planner(run_dir, DecodingConfig(proposal_blend=0.3)).proposal_blend
        assert given == ProposalBlend(share=0.3)
        assert load_language_planner(run_dir, DecodingConfig(proposal_blend=0.0)).proposal_blend is None
        plan = ["plan", "--model", str(run_dir), "--data", str(data), "--limit", "2", "--workers", "1"]
        assert main([*plan, "--out", str(tmp_path / "saved.jsonl")]) == 0
        assert "proposal blended in at share 0.6, 1 meta actions at their own" in capsys.readouterr().out
        assert main([*plan, "--out", str(tmp_path / "none.jsonl"), "--proposal-blend", "0"]) == 0
        assert "proposal blended" not in capsys.readouterr().out
    finally:
        (run_dir / BLEND_FILE).unlink()


def test_the_experiment_fits_the_blend_on_train_frames_saves_it_in_the_run_and_resumes(run, tmp_path, capsys):
    run_dir, data = run
    study = fit_run_blend(run_dir, data, tmp_path / "fit", sample=12, min_frames=3, into_run=False)
    assert study.frames == 12 and len((tmp_path / "fit" / ANSWERS_FILE).read_text().splitlines()) == 12
    assert not (run_dir / BLEND_FILE).exists()  # --no-into-run
    best = min(study.per_share, key=lambda share: (study.per_share[share][0], share))
    assert study.blend.share == best and ProposalBlend.load(tmp_path / "fit") == study.blend
    assert study.fitted[0] <= study.per_share[best][0] + 1e-12  # the table does no worse on its own frames
    record = json.loads((tmp_path / "fit" / STUDY_FILE).read_text())
    assert record["blend"] == study.blend.model_dump() and len(record["per_share"]) == len(SHARES)

    # Through the command, into the same directory: the answers are reused, and the run gets the blend.
    answers = (tmp_path / "fit" / ANSWERS_FILE).read_text()
    command = ["experiment", "proposal-blend", "--model", str(run_dir), "--data", str(data)]
    try:
        assert main([*command, "--sample", "12", "--min-frames", "3", "--out", str(tmp_path / "fit")]) == 0
        assert (tmp_path / "fit" / ANSWERS_FILE).read_text() == answers
        assert ProposalBlend.load(run_dir) == study.blend
        printed = capsys.readouterr().out
        assert "12 train frames" in printed and "share 0.8: avg L2" in printed and "held-out scenes" in printed
        # Other settings into the same directory would mix answers: refused in one line.
        assert main([*command, "--sample", "6", "--out", str(tmp_path / "fit")]) == 1
        assert "other settings" in capsys.readouterr().err
    finally:
        (run_dir / BLEND_FILE).unlink(missing_ok=True)


def test_the_experiment_refuses_a_run_without_a_proposal(tmp_path, capsys):
    data = write_varied_dataset(tmp_path / "data", count=20, scenes=5)
    plain = train_language_model(
        data, tmp_path / "plain", replace(TINY_TRAINING, max_steps=1, evaluations=1, proposal=NO_PROPOSAL)
    ).run_dir
    with pytest.raises(GptDriverError, match="reads no learned proposal"):
        fit_run_blend(plain, data, tmp_path / "fit")
    assert main(["experiment", "proposal-blend", "--model", str(plain), "--data", str(data), "--out", "x"]) == 1
    assert "reads no learned proposal" in capsys.readouterr().err
