"""The config objects are the single source of the options: every field of DecodingConfig,
TrainingConfig and PromptConfig has an option of its name (or is listed here as deliberately not
exposed), every option of those commands is a field or a listed command-level option, and each
option's value reaches its field."""

from __future__ import annotations

from dataclasses import fields

import pytest
import typer

from gptdriver.cli import app, main
from gptdriver.language.prompts import PromptConfig
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.training import TrainingConfig
from lm_support import write_varied_dataset

PLAN_OWN = {
    "model",
    "data",
    "out",
    "split",
    "reasoning",
    "limit",
    "sample",
    "workers",
    "base_url",
    "concurrency",
    "retry_failed",
    "memory_data",
}
TRAIN_OWN = {"data", "out", "resume", "from_scratch", "size", "threads"}
TRAIN_NOT_EXPOSED = {"lora_rank", "word_vocab_size", "eval_frames", "evaluations"}  # library knobs, tests only
TRAIN_CONVERTED = {"embedded": "size"}  # the field holds the size's EmbeddedModelConfig, --size names it
SERVE_OWN = {"model", "port", "host", "max_batch", "batch_wait_ms", "faults", "api_key"}
# What the server decodes with beyond sampling and reflection is the library's default: serving answers as plan does.
SERVE_DECODING = {"samples", "temperature", "seed", "reflection"}
PROMPT_COMMANDS = {
    "export": {"data", "fmt", "out", "split", "fraction", "seed", "no_reasoning", "price_per_million", "overwrite"},
    "prompt": {"data", "index", "token", "split", "no_reasoning"},
    "tokens": {"data", "index", "token", "split", "tokenizer", "show_pieces", "no_reasoning"},
    "finetune-openai": {
        "data",
        "model",
        "out",
        "split",
        "fraction",
        "seed",
        "suffix",
        "n_epochs",
        "base_url",
        "poll_seconds",
        "no_wait",
        "no_reasoning",
    },
}
# The memory and the proposal need the frame's dataset at planning time: an exported chat cannot carry them.
PROMPT_WITHOUT_TOOLS = {"export", "finetune-openai"}
TOOL_FIELDS = {"memory_k", "proposal"}


def names_of(config_class) -> set[str]:
    return {field.name for field in fields(config_class)}


def options_of(command: str) -> set[str]:
    group = typer.main.get_command(app)
    return {param.name for param in group.commands[command].params}


def test_plan_takes_every_decoding_field_and_nothing_else():
    assert options_of("plan") - PLAN_OWN == names_of(DecodingConfig)


def test_serve_takes_the_sampling_fields_of_decoding():
    assert SERVE_DECODING <= names_of(DecodingConfig)
    assert options_of("serve") - SERVE_OWN == SERVE_DECODING


def test_train_takes_every_training_field_but_the_listed_ones():
    exposed = names_of(TrainingConfig) - TRAIN_NOT_EXPOSED - set(TRAIN_CONVERTED)
    assert TRAIN_NOT_EXPOSED <= names_of(TrainingConfig)
    assert options_of("train") - TRAIN_OWN == exposed


@pytest.mark.parametrize("command", sorted(PROMPT_COMMANDS))
def test_prompt_commands_take_the_prompt_fields(command):
    wanted = names_of(PromptConfig) - (TOOL_FIELDS if command in PROMPT_WITHOUT_TOOLS else set())
    assert options_of(command) - PROMPT_COMMANDS[command] == wanted


@pytest.fixture
def data(tmp_path):
    return write_varied_dataset(tmp_path / "data", count=8)


def test_every_plan_option_reaches_its_decoding_field(data, tmp_path, monkeypatch):
    from gptdriver.planners import split_planning

    seen = []

    def capture(spec, frames, out, decoding, **options):
        seen.append(decoding)
        raise typer.Exit(0)

    monkeypatch.setattr(split_planning, "plan_split", capture)
    common = ["plan", "--model", "embedded", "--data", str(data), "--out", str(tmp_path / "p.jsonl")]
    greedy = [
        "--batch-size",
        "3",
        "--no-constrained",
        "--max-new-tokens",
        "7",
        "--no-consistent-numbers",
        "--mode-numbers",
    ]
    greedy += ["--greedy-meta-action", "--seed", "5", "--dtype", "float32", "--threads", "1", "--temperature", "0.9"]
    greedy += ["--no-reflection", "--reflection-margin", "0.2", "--proposal-blend", "0.25"]
    assert main(common + greedy) == 0
    assert main(common + ["--samples", "2", "--sample-reasoning", "--reflection-lanes"]) == 0
    expected = [
        dict(
            batch_size=3,
            constrained=False,
            max_new_tokens=7,
            consistent_numbers=False,
            median_numbers=False,
            weigh_meta_actions=False,
            seed=5,
            dtype="float32",
            threads=1,
            temperature=0.9,
            reflection=False,
            reflection_margin_m=0.2,
            proposal_blend=0.25,
        ),
        dict(samples=2, sample_reasoning=True, reflection=True, reflection_lanes=True),
    ]
    for decoding, values in zip(seen, expected, strict=True):
        assert {name: getattr(decoding, name) for name in values} == values
    # Every field was set away from its default by some option: none is left without one.
    default = DecodingConfig()
    changed = {
        name
        for decoding in seen
        for name in names_of(DecodingConfig)
        if getattr(decoding, name) != getattr(default, name)
    }
    assert changed == names_of(DecodingConfig)


def test_every_train_option_reaches_its_training_field(data, tmp_path, monkeypatch):
    from gptdriver.planners.lm import run as runs
    from gptdriver.planners.lm import training
    from gptdriver.planners.lm.embedded import embedded_size

    seen = []

    def capture(data, out, config, **options):
        seen.append(config)
        raise typer.Exit(0)

    monkeypatch.setattr(training, "train_language_model", capture)
    common = ["train", "--data", str(data), "--out", str(tmp_path / "run")]
    new_model = ["--from-scratch", "--size", "tiny", "--number-split", "digits", "--fraction", "0.5", "--epochs", "2"]
    new_model += ["--max-steps", "3", "--max-minutes", "1", "--fit-to-time", "--seed", "4", "--no-reasoning", "--full"]
    new_model += ["--batch-size", "2", "--lr", "0.01", "--motion-hint", "--map", "--number-loss", "0.5", "--bf16"]
    new_model += ["--system", "full", "--threads", "1", "--memory", "3", "--proposal", "ego-mlp"]
    assert main(common + new_model) == 0
    assert main(common + ["--model", "hf:some/model"]) == 0
    assert main(common + ["--init-from", "embedded"]) == 0
    scratch, hf, continued = seen
    assert scratch.embedded == embedded_size("tiny") and scratch.number_split == "digits" and scratch.init_from is None
    assert (scratch.fraction, scratch.epochs, scratch.max_steps, scratch.max_minutes) == (0.5, 2.0, 3, 1.0)
    assert (scratch.fit_to_time, scratch.seed, scratch.reasoning, scratch.lora, scratch.batch_size) == (
        True,
        4,
        False,
        False,
        2,
    )
    assert (scratch.learning_rate, scratch.motion_hint, scratch.map_section) == (0.01, True, True)
    assert (scratch.number_loss_weight, scratch.bf16, scratch.system_variant) == (0.5, True, "full")
    assert (scratch.memory_k, scratch.proposal) == (3, "ego-mlp")
    assert hf.model == "hf:some/model" and hf.init_from is None
    assert continued.init_from == str(runs.packaged_embedded_dir())
    default = TrainingConfig()
    changed = {
        name for config in seen for name in names_of(TrainingConfig) if getattr(config, name) != getattr(default, name)
    }
    assert changed == names_of(TrainingConfig) - TRAIN_NOT_EXPOSED


def test_reflection_reaches_the_closed_loop_and_the_server(tmp_path, monkeypatch):
    from gptdriver.closedloop import runner
    from gptdriver.serving import runs

    seen = []

    def capture_run(settings, episodes, out, **options):
        seen.append(settings.decoding().reflection)
        raise typer.Exit(0)

    def capture_app(spec, **options):
        seen.append(options["decoding"].reflection)
        raise typer.Exit(0)

    monkeypatch.setattr(runner, "run_closed_loop", capture_run)
    monkeypatch.setattr(runs, "app_for_run", capture_app)
    loop = ["closed-loop", "--planner", "embedded", "--env", "highway", "--out", str(tmp_path / "cl")]
    assert main(loop) == 0 and main([*loop, "--no-reflection"]) == 0
    serve = ["serve", "--model", "embedded", "--port", "0"]
    assert main(serve) == 0 and main([*serve, "--no-reflection"]) == 0
    assert seen == [True, False, True, False]
