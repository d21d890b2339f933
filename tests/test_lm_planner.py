"""The language-model planner over any backend, and resumable planning into a predictions file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gptdriver.dataset.predictions import read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.language import formatting
from gptdriver.language.chat import Completion
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.lm.blend import ProposalBlend
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.planning import plan_to_file
from gptdriver.planners.spec import load_language_planner
from gptdriver.testing import make_frame


class ScriptedBackend:
    """Answers each prompt with the human future of its frame, or a scripted failure."""

    name = "scripted"

    def __init__(self, frames, broken=(), errors=()):
        encoder = PromptEncoder()
        self.frames = {encoder.user_message(f.observation): f for f in frames}
        self.broken, self.errors = set(broken), set(errors)
        self.calls = []

    def complete(self, prompts, *, reasoning=True):
        self.calls.append(len(prompts))
        out = []
        for prompt in prompts:
            frame = self.frames[prompt.user]
            if frame.token in self.errors:
                out.append(Completion("", 10, 0, 0.1, error="timeout after 3 retries"))
            elif frame.token in self.broken:
                out.append(Completion("Meta Action: STOP\nTrajectory:\n[(1.00,2.00)]", 10, 5, 0.1))
            else:
                text = (
                    "Thoughts:\n - Notable Objects from Perception: car at (1.00,5.00)\n"
                    "   Potential Effects from Prediction: x\n"
                )
                text += "Meta Action: MOVE FORWARD\nTrajectory:\n" + formatting.point_list(frame.truth.future)
                out.append(Completion(text, 10, 40, 0.1))
        return out


@pytest.fixture()
def frames():
    return [make_frame(token=f"t{i}", scene_id=f"s{i % 3}", speed=2.0 + i) for i in range(7)]


def test_parsed_answers_become_plans_and_failures_stay_invalid(frames):
    backend = ScriptedBackend(frames, broken={"t1"}, errors={"t2"})
    plans = LanguageModelPlanner(backend).plan([f.observation for f in frames])
    assert [p.token for p in plans] == [f.token for f in frames]
    good = plans[0]
    np.testing.assert_allclose(good.trajectory, np.round(frames[0].truth.future, 2))
    assert (
        good.failure is None and good.meta_action == "MOVE FORWARD" and good.notable_objects == ["car at (1.00,5.00)"]
    )
    assert (
        good.prompt_tokens == 10
        and good.completion_tokens == 40
        and good.latency_s == 0.1
        and "Trajectory" in good.text
    )
    assert plans[1].trajectory is None and plans[1].failure == "wrong_count" and plans[1].text.startswith("Meta Action")
    assert (
        plans[2].trajectory is None and plans[2].failure.startswith("backend_error") and "timeout" in plans[2].failure
    )


def test_a_proposal_blend_mixes_each_answer_with_the_proposal(frames):
    backend = ScriptedBackend(frames, broken={"t1"})
    offset = np.array([[0.5, -1.0]] * 6)
    proposals = {f.token: f.truth.future + offset for f in frames}
    asked = []

    def proposal(observation):
        asked.append(observation.token)
        return None if observation.token == "t3" else proposals[observation.token]

    planner = LanguageModelPlanner(
        backend, reflection=False, candidate_sources={"proposal": proposal}, proposal_blend=0.25
    )
    plans = planner.plan([f.observation for f in frames])
    answer = np.round(frames[0].truth.future, 2)
    np.testing.assert_allclose(plans[0].trajectory, 0.75 * answer + 0.25 * proposals["t0"])
    assert plans[0].text.endswith(formatting.point_list(answer))  # the text stays the model's answer
    assert plans[1].trajectory is None and plans[1].failure == "wrong_count"  # a failure is not rescued
    np.testing.assert_allclose(plans[3].trajectory, np.round(frames[3].truth.future, 2))  # no proposal: the answer
    assert "t1" not in asked  # the proposal is asked for valid answers only
    with pytest.raises(GptDriverError, match="reads a learned proposal"):
        LanguageModelPlanner(backend, proposal_blend=0.5)


def test_fallback_is_constant_velocity_from_the_velocity_vector():
    frame = make_frame(speed=8.0)
    trajectory = LanguageModelPlanner.fallback_trajectory(frame.observation)
    np.testing.assert_allclose(trajectory, np.column_stack([np.zeros(6), 8.0 * 0.5 * np.arange(1, 7)]))


def test_plan_to_file_resumes_after_a_kill_and_matches_an_uninterrupted_run(frames, tmp_path):
    uninterrupted = tmp_path / "full.jsonl"
    plan_to_file(LanguageModelPlanner(ScriptedBackend(frames, broken={"t4"})), frames, uninterrupted, batch_size=3)

    resumed = tmp_path / "resumed.jsonl"
    plan_to_file(LanguageModelPlanner(ScriptedBackend(frames[:3], broken={"t4"})), frames[:3], resumed, batch_size=3)
    # A writer killed in the middle of its next batch leaves a torn line.
    first_of_next = json.loads(uninterrupted.read_text().splitlines()[3])
    with open(resumed, "a") as handle:
        handle.write(json.dumps(first_of_next)[:25])
    backend = ScriptedBackend(frames, broken={"t4"})
    with pytest.warns(UserWarning, match="incomplete last line"):
        outcome = plan_to_file(LanguageModelPlanner(backend), frames, resumed, batch_size=3)
    assert (outcome.planned, outcome.skipped) == (4, 3) and backend.calls == [3, 1]  # the same batches as the full run

    def records(path):
        return [
            {k: v for k, v in json.loads(line).items() if k != "latency_s"} for line in path.read_text().splitlines()
        ]

    assert records(resumed) == records(uninterrupted)
    plans = read_predictions(resumed)
    assert len(plans) == 7 and plans["t4"].trajectory is None and plans["t4"].failure == "wrong_count"
    # A run over a finished file plans nothing.
    outcome = plan_to_file(LanguageModelPlanner(ScriptedBackend(frames)), frames, resumed)
    assert (outcome.planned, outcome.skipped, outcome.retried) == (0, 7, 0)


def test_plan_to_file_retries_transport_failures_and_keeps_answer_failures(frames, tmp_path):
    out = tmp_path / "p.jsonl"
    first = plan_to_file(LanguageModelPlanner(ScriptedBackend(frames, broken={"t4"}, errors={"t2", "t5"})), frames, out)
    assert sorted(p.token for p in first.transport_failures) == ["t2", "t5"]
    assert read_predictions(out)["t2"].transport_failed and not read_predictions(out)["t4"].transport_failed

    kept = ScriptedBackend(frames, broken={"t4"})
    assert plan_to_file(LanguageModelPlanner(kept), frames, out, retry_failed=False).planned == 0 and kept.calls == []

    backend = ScriptedBackend(frames, broken={"t4"})
    again = plan_to_file(LanguageModelPlanner(backend), frames, out, batch_size=3)
    assert (again.planned, again.skipped, again.retried, again.transport_failures) == (2, 5, 2, [])
    assert backend.calls == [2]  # only the two failed in transit; t4's unparseable answer is final
    plans = read_predictions(out)
    assert len(plans) == 7 and plans["t2"].valid and plans["t5"].valid and plans["t4"].failure == "wrong_count"


def test_plan_to_file_refuses_a_directory(frames, tmp_path):
    with pytest.raises(GptDriverError, match="directory"):
        plan_to_file(LanguageModelPlanner(ScriptedBackend(frames)), frames, tmp_path)
    with pytest.raises(GptDriverError, match="batch size"):
        plan_to_file(LanguageModelPlanner(ScriptedBackend(frames)), frames, tmp_path / "p.jsonl", batch_size=0)


def test_the_shipped_checkpoint_loads_through_the_registry_and_plans():
    """`--model embedded` names the packaged run; load_planner finds it by its config's planner name."""
    from gptdriver.planners.lm.run import packaged_embedded_dir
    from gptdriver.planners.registry import load_planner
    from gptdriver.testing import make_frame

    planner = load_planner(packaged_embedded_dir())
    (plan,) = planner.plan([make_frame(objects=[{"xy": (0.0, 15.0)}]).observation])
    assert plan.valid and plan.trajectory.shape == (6, 2)  # constrained decoding always parses
    assert plan.text and "Trajectory:" in plan.text
    # It reads its proposal, and blends it in at the shares by meta action fitted for it and shipped with it.
    shipped = ProposalBlend.load(packaged_embedded_dir())
    assert shipped is not None and shipped.by_meta_action and planner.proposal_blend == shipped
    alone = load_language_planner("embedded", DecodingConfig(proposal_blend=0.0))
    assert alone.proposal_blend is None


def test_the_shipped_checkpoint_records_reproducible_data_not_machine_paths():
    """Its config names the corpus relative to where the recipe ran, and the recipe that made it."""
    from gptdriver.planners.lm.run import packaged_embedded_dir, read_run_config

    config_text = (packaged_embedded_dir() / "config.json").read_text()
    assert '"/' not in config_text  # no absolute path anywhere
    training = read_run_config(packaged_embedded_dir()).training
    # A run name, as --init-from takes.
    assert training["data"] == "corpus/all-light" and training["init_from"] == "run7"
    script = Path(__file__).resolve().parents[1] / training["recipe"].split()[0]
    recipe = script.read_text()
    assert "--out corpus/all-light" in recipe and "--init-from run7 --out run8" in recipe
