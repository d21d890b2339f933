"""The train and plan commands: thin wrappers, resumable output, clear errors for user mistakes."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset
from gptdriver.dataset.predictions import read_predictions
from gptdriver.language.chat import chat_prompt
from gptdriver.planners.spec import load_language_planner
from lm_support import write_varied_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_varied_dataset(tmp_path_factory.mktemp("cli-data") / "data", count=24)


@pytest.fixture(scope="module")
def run_dir(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-run") / "run"
    code = main(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(out),
            "--from-scratch",
            "--size",
            "tiny",
            "--epochs",
            "1",
            "--no-reasoning",
            "--batch-size",
            "8",
        ]
    )
    assert code == 0
    return out


def test_train_then_plan_writes_one_record_per_frame_and_resumes(run_dir, data, tmp_path, capsys):
    assert (run_dir / "model" / "model.safetensors").exists()
    out = tmp_path / "preds.jsonl"
    val = [f.token for f in load_dataset(data).split("val")]
    assert (
        main(
            [
                "plan",
                "--model",
                str(run_dir),
                "--data",
                str(data),
                "--out",
                str(out),
                "--limit",
                "3",
                "--batch-size",
                "2",
            ]
        )
        == 0
    )
    assert list(read_predictions(out)) == val[:3]
    capsys.readouterr()
    assert main(["plan", "--model", str(run_dir), "--data", str(data), "--out", str(out), "--batch-size", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"planned {len(val) - 3} frames" in printed and "3 already in" in printed
    plans = read_predictions(out)
    assert list(plans) == val and all(p.valid for p in plans.values())
    # The summary counts self-reflection as this run's records hold it.
    fired = [plans[token].reflection for token in val[3:] if plans[token].reflection is not None]
    changed = sum(reflection.changed for reflection in fired)
    later = sum(reflection.contact_s is not None for reflection in fired)
    assert (
        f"reflection fired on {len(fired)} of {len(val) - 3} frames ({changed} re-planned, {later} of them to a "
        f"later contact with nothing collision-free; {len(fired) - changed} kept" in printed
    )
    record = json.loads(out.read_text().splitlines()[0])
    assert {"token", "trajectory", "failure", "text", "prompt_tokens", "completion_tokens", "latency_s"} <= set(record)


def test_unconstrained_answers_that_do_not_parse_are_recorded_with_their_reason(run_dir, data, tmp_path):
    out = tmp_path / "free.jsonl"
    code = main(
        [
            "plan",
            "--model",
            str(run_dir),
            "--data",
            str(data),
            "--out",
            str(out),
            "--no-constrained",
            "--max-new-tokens",
            "8",
            "--limit",
            "4",
        ]
    )
    assert code == 0
    plans = read_predictions(out)
    assert len(plans) == 4
    assert all((p.trajectory is None) == (p.failure is not None) for p in plans.values())
    assert any(p.failure for p in plans.values())  # 8 tokens cannot hold a trajectory


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["plan", "--model", "{tmp}/nowhere"], "no such run directory"),
        (["plan", "--model", "{tmp}"], "not a run directory"),
        (["plan", "--model", "{run}", "--split", "test"], "no split 'test'"),
        (["plan", "--model", "{run}", "--dtype", "half"], "unknown dtype"),
        (["plan", "--model", "hf:"], "needs a path"),
        (["plan", "--model", "{run}", "--limit", "2", "--sample", "2"], "not both"),
        (["plan", "--model", "{run}", "--samples", "4", "--no-constrained"], "need constrained decoding"),
        (["plan", "--model", "{run}", "--samples", "4", "--temperature", "0"], "temperature must be positive"),
        (["plan", "--model", "openai:gpt-4o", "--samples", "4"], "--samples works with local models"),
        (["plan", "--model", "{run}", "--sample-reasoning"], "--sample-reasoning needs --samples"),
        (["plan", "--model", "{run}", "--samples", "2", "--sample-reasoning", "--weigh-meta-actions"], "choose one"),
        (["train", "--model", "gpt2", "--out", "{tmp}/r"], "model spec 'gpt2': here it must be embedded, hf:PATH"),
        (["train", "--from-scratch", "--number-split", "words", "--out", "{tmp}/r"], "number split"),
        (["train", "--from-scratch", "--size", "huge", "--out", "{tmp}/r"], "embedded model size"),
        (["train", "--init-from", "{run}", "--size", "tiny", "--out", "{tmp}/r"], "add --from-scratch"),
        (["train", "--init-from", "{run}", "--from-scratch", "--out", "{tmp}/r"], "not both"),
        (["train", "--init-from", "{tmp}/nowhere", "--out", "{tmp}/r"], "no such run directory"),
        (["train", "--fraction", "2", "--out", "{tmp}/r"], "--fraction"),
        (["train", "--fit-to-time", "--out", "{tmp}/r"], "give --max-minutes too"),
        (["train", "--number-loss", "-1", "--out", "{tmp}/r"], "number_loss_weight (--number-loss) must be 0 or more"),
    ],
)
def test_user_mistakes_exit_1_with_one_line(arguments, message, run_dir, data, tmp_path, capsys):
    filled = [a.format(tmp=tmp_path, run=run_dir) for a in arguments]
    if filled[0] == "plan":
        filled += ["--data", str(data), "--out", str(tmp_path / "p.jsonl")]
    else:
        filled += ["--data", str(data)]
    assert main(filled) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_embedded_means_the_packaged_checkpoint(run_dir, data, tmp_path, monkeypatch, capsys):
    from gptdriver.planners.lm import run as runs

    arguments = ["plan", "--model", "embedded", "--data", str(data), "--out", str(tmp_path / "p.jsonl"), "--limit", "2"]
    monkeypatch.setattr(runs, "packaged_embedded_dir", lambda: tmp_path / "not-installed")
    assert main(arguments) == 1
    err = capsys.readouterr().err
    assert "train one first" in err and "Traceback" not in err
    monkeypatch.setattr(runs, "packaged_embedded_dir", lambda: run_dir)
    assert main(arguments) == 0 and len(read_predictions(tmp_path / "p.jsonl")) == 2


def test_plan_sample_plans_an_even_spread_of_the_split(run_dir, data, tmp_path):
    from gptdriver.dataset import even_spread

    out = tmp_path / "sample.jsonl"
    val = load_dataset(data).split("val")
    assert (
        main(
            [
                "plan",
                "--model",
                str(run_dir),
                "--data",
                str(data),
                "--out",
                str(out),
                "--sample",
                "3",
                "--batch-size",
                "3",
            ]
        )
        == 0
    )
    assert list(read_predictions(out)) == [f.token for f in even_spread(val, 3)] != [f.token for f in val[:3]]


def test_plan_samples_writes_the_median_of_sampled_trajectories(run_dir, data, tmp_path, capsys):
    greedy, sampled, again = (tmp_path / f"{name}.jsonl" for name in ("greedy", "sampled", "again"))
    common = ["plan", "--model", str(run_dir), "--data", str(data), "--limit", "3"]
    assert main([*common, "--out", str(greedy)]) == 0
    assert main([*common, "--out", str(sampled), "--samples", "5", "--temperature", "2", "--batch-size", "2"]) == 0
    assert "median of 5 sampled trajectories" in capsys.readouterr().out
    assert main([*common, "--out", str(again), "--samples", "5", "--temperature", "2", "--batch-size", "3"]) == 0
    plain, median, repeat = (read_predictions(path) for path in (greedy, sampled, again))
    assert all(median[t].valid and median[t].meta_action == plain[t].meta_action for t in plain)  # one greedy reasoning
    assert any(not np.allclose(median[t].trajectory, plain[t].trajectory) for t in plain)
    assert all(np.allclose(median[t].trajectory, repeat[t].trajectory) for t in plain)  # seeded, whatever the batch


@pytest.mark.slow  # decodes with the shipped checkpoint or trains
def test_plan_reports_its_number_decoding_and_samples_reasoning_on_request(run_dir, data, tmp_path, capsys):
    common = ["plan", "--model", str(run_dir), "--data", str(data), "--limit", "3"]
    assert main([*common, "--out", str(tmp_path / "on.jsonl")]) == 0
    out = capsys.readouterr().out
    assert "numbers kept near a boundary" in out and "numbers at the median" in out
    assert main([*common, "--out", str(tmp_path / "mode.jsonl"), "--mode-numbers"]) == 0
    assert "numbers at the median" not in capsys.readouterr().out
    median, mode = (read_predictions(tmp_path / name) for name in ("on.jsonl", "mode.jsonl"))
    # This barely trained model's beliefs are wide: its medians and modes part somewhere.
    assert any(not np.allclose(median[t].trajectory, mode[t].trajectory) for t in median)
    assert main([*common, "--out", str(tmp_path / "off.jsonl"), "--no-consistent-numbers"]) == 0
    assert "near a boundary" not in capsys.readouterr().out
    sampled = tmp_path / "sampled.jsonl"
    assert main([*common, "--out", str(sampled), "--samples", "4", "--temperature", "2", "--sample-reasoning"]) == 0
    assert "reasoning sampled too" in capsys.readouterr().out
    # This run answers without reasoning; test_lm_constrained checks that sampled reasonings differ.
    assert len(read_predictions(sampled)) == 3 and all(p.valid for p in read_predictions(sampled).values())


@pytest.mark.slow  # decodes with the shipped checkpoint or trains
def test_plan_weighs_the_meta_actions_of_the_shipped_checkpoint_unless_told_not_to(data, tmp_path, capsys):
    """The shipped checkpoint reasons, so its answers weigh the likely meta actions by default."""
    common = ["plan", "--model", "embedded", "--data", str(data), "--limit", "6", "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "weighed.jsonl")]) == 0
    counted = re.search(r"(\d+) answers weighed over several meta actions", capsys.readouterr().out)
    assert counted and int(counted.group(1)) >= 1
    assert main([*common, "--out", str(tmp_path / "greedy.jsonl"), "--greedy-meta-action"]) == 0
    assert "answers weighed" not in capsys.readouterr().out
    weighed, greedy = (read_predictions(tmp_path / name) for name in ("weighed.jsonl", "greedy.jsonl"))
    assert all(p.valid for p in weighed.values()) and weighed.keys() == greedy.keys()
    assert any(not np.allclose(weighed[t].trajectory, greedy[t].trajectory) for t in weighed)
    # Sampling the reasoning turns weighing off by itself (the two are alternatives).
    assert main([*common, "--out", str(tmp_path / "sampled.jsonl"), "--samples", "2", "--sample-reasoning"]) == 0
    assert "answers weighed" not in capsys.readouterr().out


@pytest.mark.slow  # decodes with the shipped checkpoint or trains
def test_train_starts_from_the_shipped_checkpoint_and_inherits_its_prompt(run_dir, data, tmp_path, monkeypatch):
    from gptdriver.planners.lm import run as runs

    monkeypatch.setattr(runs, "packaged_embedded_dir", lambda: run_dir)
    hinted, inherited = tmp_path / "hinted", tmp_path / "inherited"
    common = ["--data", str(data), "--max-steps", "2", "--no-reasoning", "--batch-size", "4"]
    assert main(["train", "--out", str(hinted), "--motion-hint", *common]) == 0
    assert main(["train", "--out", str(inherited), "--init-from", str(hinted), *common]) == 0

    assert json.loads((hinted / "metrics.json").read_text())["steps"] == 2
    first, second = runs.read_run_config(hinted), runs.read_run_config(inherited)
    assert first.training["init_from"] == str(run_dir) and second.training["init_from"] == str(hinted)
    assert first.tokenizer == runs.read_run_config(run_dir).tokenizer  # the starting run's tokenizer carries over
    shipped_vocab = json.loads((run_dir / "model" / "tokenizer.json").read_text())["model"]["vocab"]
    assert json.loads((inherited / "model" / "tokenizer.json").read_text())["model"]["vocab"] == shipped_vocab
    assert not runs.read_run_config(run_dir).prompt["motion_hint"]
    assert first.prompt["motion_hint"] and second.prompt["motion_hint"]  # None inherits from init_from
    planner = load_language_planner(inherited)
    observation = load_dataset(data).split("val")[0].observation
    assert "Constant-Velocity Rollout" in planner.encoder.user_message(observation)
    # The planner decodes the trajectory as the run was trained to write it: absolute, two decimals.
    answer = planner.backend.complete([chat_prompt(observation, planner.encoder, reasoning=False)], reasoning=False)[0]
    assert re.fullmatch(r"\[(\(-?\d+\.\d\d,-?\d+\.\d\d\)(, )?){6}\]", answer.text.strip()), answer.text


@pytest.mark.parametrize("retired", ["--acceleration-hint", "--answer-offsets", "--meta-action-weight", "--decimals"])
def test_retired_train_options_are_usage_errors(retired, data, tmp_path, capsys):
    value = [] if retired in ("--acceleration-hint", "--answer-offsets") else ["1"]
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "r"), retired, *value]) == 2
    assert "No such option" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_help_teaches_with_examples(capsys):
    for command in ("train", "plan"):
        assert main([command, "--help"]) == 0
        assert f"gptdriver {command} --" in capsys.readouterr().out
