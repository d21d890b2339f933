"""The prompt's tools (issue 22): the proposal section, the memory and the proposal built from the
train split, saved in a training run and read back with it, and rebuilt with --memory DATA."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset
from gptdriver.errors import GptDriverError
from gptdriver.language import formatting
from gptdriver.language.chat import chat_prompt
from gptdriver.language.prompts import MISSION_GOAL_SECTION, PROPOSAL_SECTION, PromptConfig, PromptEncoder
from gptdriver.planners.lm.run import read_run_config
from gptdriver.planners.lm.training import NO_PROPOSAL, train_language_model
from gptdriver.planners.memory import MEMORY_INDEX_FILE
from gptdriver.planners.prompt_tools import PROPOSAL_DIR, PromptTools
from gptdriver.planners.registry import load_planner
from gptdriver.planners.spec import load_language_planner
from gptdriver.testing import make_frame
from lm_support import TINY_TRAINING, write_varied_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

PROPOSED = np.column_stack([np.full(6, 0.25), 4.0 * np.arange(1, 7)])


def test_the_proposal_section_writes_the_tools_trajectory_before_the_mission_goal():
    frame = make_frame(speed=8.0)
    plain = PromptEncoder(PromptConfig()).user_message(frame.observation)
    encoder = PromptEncoder(PromptConfig(proposal="ego-mlp"), proposals=lambda observation: PROPOSED)
    lines = encoder.user_message(frame.observation).splitlines()
    line = next(text for text in lines if text.startswith(PROPOSAL_SECTION))
    assert line == f"{PROPOSAL_SECTION} {formatting.point_list(PROPOSED)}"
    assert lines.index(line) == next(i for i, text in enumerate(lines) if text.startswith(MISSION_GOAL_SECTION)) - 1
    assert [text for text in lines if text != line] == plain.splitlines()  # nothing else moves
    assert "Learned Proposal:" in encoder.system_message()
    assert "Learned Proposal" not in PromptEncoder().system_message()
    failed = PromptEncoder(PromptConfig(proposal="ego-mlp"), proposals=lambda observation: None)
    assert f"{PROPOSAL_SECTION} unknown" in failed.user_message(frame.observation)


def test_a_proposal_section_without_a_tool_or_with_a_bad_name_is_a_one_line_error():
    with pytest.raises(GptDriverError, match="needs a fitted ego-mlp"):
        PromptEncoder(PromptConfig(proposal="ego-mlp"))
    with pytest.raises(GptDriverError, match="names a learned planner"):
        PromptConfig(proposal="")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_varied_dataset(tmp_path_factory.mktemp("tools") / "data", count=40, scenes=10)


def test_tools_are_built_from_the_train_split_with_out_of_fold_proposals(data):
    dataset = load_dataset(data)
    config = PromptConfig(memory_k=2, proposal="ego-mlp")
    tools = PromptTools.of_dataset(config, dataset)
    train, val = dataset.split("train"), dataset.split("val")
    assert len(tools.memory) == len(train) and tools.proposal.known.keys() == {f.token for f in train}
    # a train frame reads its out-of-fold proposal, a val frame the planner fitted on every train frame
    in_sample = tools.proposal.planner.plan([train[0].observation])[0].trajectory
    assert not np.allclose(tools.proposal.proposal(train[0].observation), in_sample)
    np.testing.assert_array_equal(
        tools.proposal.proposal(val[0].observation), tools.proposal.planner.plan([val[0].observation])[0].trajectory
    )
    user = tools.encoder(config).user_message(val[0].observation)
    assert PROPOSAL_SECTION in user and "Experience Memory:" in user
    assert PromptTools.of_dataset(PromptConfig(), dataset) == PromptTools()  # nothing asked, nothing fitted


@pytest.mark.parametrize(("name", "message"), [("constant-velocity", "learned baseline"), ("nope", "nope")])
def test_a_proposal_that_learns_nothing_or_does_not_exist_is_refused(data, name, message):
    with pytest.raises(GptDriverError, match=message):
        PromptTools.of_dataset(PromptConfig(proposal=name), load_dataset(data))


@pytest.mark.slow  # trains
def test_a_run_trained_with_its_tools_plans_with_them_and_memory_data_rebuilds_the_memory(data, tmp_path):
    config = replace(TINY_TRAINING, max_steps=2, evaluations=1, memory_k=1, proposal="ego-mlp")
    run = train_language_model(data, tmp_path / "run", config).run_dir
    assert (run / MEMORY_INDEX_FILE).exists() and (run / PROPOSAL_DIR / "config.json").exists()
    planner = load_language_planner(run)
    val = load_dataset(data).split("val")
    user = chat_prompt(val[0].observation, planner.encoder, reasoning=False).user
    saved = load_planner(run / PROPOSAL_DIR).plan([val[0].observation])[0].trajectory
    assert f"{PROPOSAL_SECTION} {formatting.point_list(saved)}" in user
    assert all(plan.valid for plan in planner.plan([f.observation for f in val[:2]]))

    other = write_varied_dataset(tmp_path / "other", count=32, seed=7, scenes=8)
    rebuilt = load_language_planner(run, memory_data=other)
    assert chat_prompt(val[0].observation, rebuilt.encoder, reasoning=False).user != user
    assert len(rebuilt.encoder.experiences.__self__) == len(load_dataset(other).split("train"))
    assert set(rebuilt.candidate_sources) == {"proposal", "memory"}  # reflection falls back on the tools

    # A run started from this one keeps its tools unless told otherwise, rebuilt from its own data...
    following = replace(config, memory_k=None, proposal=None, init_from=str(run), max_steps=1)
    follower = train_language_model(other, tmp_path / "follower", following).run_dir
    assert (
        read_run_config(follower).prompt["memory_k"] == 1 and read_run_config(follower).prompt["proposal"] == "ego-mlp"
    )
    assert len(load_language_planner(follower).encoder.experiences.__self__) == len(load_dataset(other).split("train"))
    # ...and "--memory 0 --proposal none" trains without them.
    off = replace(following, memory_k=0, proposal=NO_PROPOSAL)
    plain = train_language_model(data, tmp_path / "plain", off).run_dir
    assert not (plain / PROPOSAL_DIR).exists() and not (plain / MEMORY_INDEX_FILE).exists()
    assert read_run_config(plain).prompt["proposal"] is None
    with pytest.raises(GptDriverError, match="trained without --memory"):
        load_language_planner(plain, memory_data=other)
    with pytest.raises(GptDriverError, match="other settings"):  # a resume must keep its tools
        train_language_model(data, tmp_path / "run", replace(config, proposal="context-mlp"))


def test_prompt_command_shows_the_proposal_and_refuses_a_bad_one(data, capsys):
    assert main(["prompt", str(data), "--split", "val", "--index", "0", "--proposal", "ego-mlp"]) == 0
    assert PROPOSAL_SECTION in capsys.readouterr().out
    assert main(["prompt", str(data), "--index", "0", "--proposal", "constant-velocity"]) == 1
    error = capsys.readouterr().err.strip()
    assert "learned baseline" in error and len(error.splitlines()) == 1


def test_plan_memory_data_is_refused_for_models_without_a_memory(data, tmp_path, capsys):
    out = str(tmp_path / "p.jsonl")
    code = main(["plan", "--model", "openai:gpt-4o-mini", "--data", str(data), "--out", out, "--memory", str(data)])
    assert code != 0 and "openai: models have none" in capsys.readouterr().err


def test_the_tools_are_self_reflections_extra_candidates(data):
    dataset = load_dataset(data)
    tools = PromptTools.of_dataset(PromptConfig(memory_k=1, proposal="ego-mlp"), dataset)
    sources = tools.candidate_sources()
    assert set(sources) == {"proposal", "memory"}
    val = dataset.split("val")[0].observation
    np.testing.assert_array_equal(sources["proposal"](val), tools.proposal.proposal(val))
    np.testing.assert_array_equal(sources["memory"](val), tools.memory.experiences(val, 1)[0][0])
    assert PromptTools().candidate_sources() == {}
