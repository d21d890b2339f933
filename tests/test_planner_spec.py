"""Model specs: one reading of every --model / --planner value, and one-line errors naming the spec."""

from __future__ import annotations

import json

import pytest

from gptdriver.cli import main
from gptdriver.errors import GptDriverError
from gptdriver.planners.baselines import ConstantVelocityPlanner
from gptdriver.planners.lm import run as runs
from gptdriver.planners.spec import (
    LANGUAGE_MODELS,
    LOCAL_LANGUAGE_MODELS,
    TRAINABLE,
    ModelSpec,
    load_spec_planner,
    parse_model_spec,
)


def test_each_form_of_spec_is_read_as_its_kind(tmp_path):
    run_dir = tmp_path / "run"
    runs.write_run_config(run_dir, runs.RunConfig(model="embedded", reasoning=True, prompt={}))
    saved = tmp_path / "saved"
    saved.mkdir()
    (saved / "config.json").write_text(json.dumps({"planner": "ego-mlp", "config": {}}))
    assert parse_model_spec("embedded") == ModelSpec("embedded", "embedded", "embedded")
    assert parse_model_spec("hf:Qwen/Qwen2.5-0.5B") == ModelSpec("hf:Qwen/Qwen2.5-0.5B", "hf", "Qwen/Qwen2.5-0.5B")
    assert parse_model_spec("openai:ft:gpt-4o-mini:org::abc").target == "ft:gpt-4o-mini:org::abc"
    assert parse_model_spec("baseline:constant-velocity").kind == "baseline"
    assert parse_model_spec(run_dir).kind == "run" and parse_model_spec(run_dir).is_embedded
    assert parse_model_spec(str(saved)).kind == "saved" and not parse_model_spec(str(saved)).is_language_model
    assert parse_model_spec("openai:gpt-4o").is_openai and parse_model_spec("openai:gpt-4o").is_language_model


@pytest.mark.parametrize(
    ("spec", "accepted", "message"),
    [
        ("hf:", LOCAL_LANGUAGE_MODELS, "model spec 'hf:': hf:PATH needs a path or hub id after 'hf:'"),
        ("openai:", LANGUAGE_MODELS, "model spec 'openai:': openai:MODEL needs a name after 'openai:'"),
        ("baseline:", ("baseline",), "model spec 'baseline:': baseline:NAME needs a name"),
        ("baseline:nope", ("baseline",), "model spec 'baseline:nope': unknown baseline 'nope'"),
        ("baseline:ego-mlp", ("baseline",), "baseline ego-mlp must be trained first"),
        ("nowhere", LANGUAGE_MODELS, "nowhere: no such run directory"),
        ("gpt2", TRAINABLE, "model spec 'gpt2': here it must be embedded, hf:PATH"),
        ("openai:gpt-4o", TRAINABLE, "is openai:MODEL; here it must be embedded, hf:PATH"),
        (
            "openai:gpt-4o",
            LOCAL_LANGUAGE_MODELS,
            "model spec 'openai:gpt-4o' is openai:MODEL; here it must be embedded, a run",
        ),
        ("baseline:constant-velocity", LANGUAGE_MODELS, "is baseline:NAME; here it must be"),
    ],
)
def test_bad_specs_are_one_line_errors_naming_the_spec(spec, accepted, message):
    with pytest.raises(GptDriverError) as caught:
        parse_model_spec(spec, accepted)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_a_directory_without_a_config_is_neither_a_run_nor_a_saved_planner(tmp_path):
    with pytest.raises(GptDriverError, match="not a run directory made by 'gptdriver train' nor a saved planner"):
        parse_model_spec(tmp_path)
    with pytest.raises(GptDriverError, match="not a run directory made by 'gptdriver train'$"):
        parse_model_spec(tmp_path, LANGUAGE_MODELS)


def test_an_analytic_baseline_loads_without_a_model():
    assert isinstance(load_spec_planner("baseline:constant-velocity"), ConstantVelocityPlanner)


def test_the_openai_prefix_is_one_spelling():
    from gptdriver.experiments import icl
    from gptdriver.planners import spec
    from gptdriver.planners.lm import openai_backend

    assert spec.OPENAI_PREFIX is openai_backend.OPENAI_PREFIX is icl.OPENAI_PREFIX


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["plan", "--model", "baseline:constant-velocity"], "is baseline:NAME; here it must be"),
        (["serve", "--model", "openai:gpt-4o"], "is openai:MODEL; here it must be embedded, a run directory, hf:PATH"),
        (["serve", "--model", "hf:"], "hf:PATH needs a path"),
        (["closed-loop", "--planner", "openai:gpt-4o", "--env", "highway"], "is openai:MODEL; here it must be"),
        (["experiment", "icl", "--model", "baseline:constant-velocity"], "is baseline:NAME; here it must be"),
    ],
)
def test_commands_refuse_specs_they_cannot_use_in_one_line(arguments, message, tmp_path, capsys):
    from lm_support import write_varied_dataset

    data = write_varied_dataset(tmp_path / "data", count=8)
    extra = {
        "plan": ["--data", str(data), "--out", str(tmp_path / "p.jsonl")],
        "serve": ["--port", "0"],
        "closed-loop": ["--out", str(tmp_path / "cl")],
        "experiment": ["--data", str(data), "--out", str(tmp_path / "icl")],
    }[arguments[0]]
    assert main(arguments + extra) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "icl").exists()  # nothing written before the spec is refused


def test_chat_models_get_a_second_turn_and_models_trained_to_plan_do_not():
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.lm.run import packaged_embedded_dir
    from gptdriver.planners.spec import load_language_planner, load_spec_planner

    embedded = load_language_planner("embedded")
    hf = load_language_planner(f"hf:{packaged_embedded_dir() / 'model'}", DecodingConfig(reflection=False))
    assert embedded.reflection and not embedded.second_turn
    assert hf.second_turn and not hf.reflection  # the decoding config's reflection reaches the planner
    api = load_spec_planner("openai:gpt-4o-mini", DecodingConfig(reflection=False), base_url="http://127.0.0.1:9/v1")
    assert api.second_turn and not api.reflection
