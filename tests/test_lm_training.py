"""Supervised fine-tuning: the loss mask, train -> save -> load -> plan -> evaluate, resuming."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, varied_frames, write_varied_dataset

from gptdriver.dataset import load_dataset, sample_scenes
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.run import load_language_planner, read_run_config
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from gptdriver.planners.lm.training import (
    IGNORE_INDEX, TrainingConfig, collate, tokenize_example, train_language_model,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

TINY = TrainingConfig(
    max_steps=4, batch_size=4, evaluations=2, eval_frames=2, reasoning=False,
    embedded=TINY_MODEL, word_vocab_size=TINY_WORD_VOCAB,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_varied_dataset(tmp_path_factory.mktemp("lm-data") / "data")


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("lm-run") / "run"
    return train_language_model(data, out, TINY)


def test_loss_mask_covers_only_the_answer():
    import torch

    frames = varied_frames(3)
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))
    example = build_chat(frames[0], PromptEncoder(PromptConfig(system_variant="short")))
    features = tokenize_example(tokenizer, example)
    answer_start = next(i for i, label in enumerate(features.labels) if label != IGNORE_INDEX)
    assert all(label == IGNORE_INDEX for label in features.labels[:answer_start])
    assert features.labels[answer_start:] == features.input_ids[answer_start:]
    assert tokenizer.decode(features.input_ids[:answer_start]).endswith("<|assistant|>")
    assert tokenizer.decode(features.labels[answer_start:]) == example.assistant + "<|end|>"

    # The model's loss is the cross-entropy of the answer tokens alone; padding adds nothing.
    other = tokenize_example(tokenizer, build_chat(frames[1], PromptEncoder(PromptConfig(system_variant="short"))))
    batch = collate(tokenizer.pad_token_id)([vars(features), vars(other)])
    assert batch["labels"].shape == batch["input_ids"].shape
    short = int(np.argmin([len(features.input_ids), len(other.input_ids)]))
    assert (batch["labels"][short][batch["attention_mask"][short] == 0] == IGNORE_INDEX).all()
    model = build_embedded_model(TINY_MODEL, tokenizer).eval()
    single = collate(tokenizer.pad_token_id)([vars(features)])
    with torch.no_grad():
        loss = model(**single).loss
        logits = model(input_ids=single["input_ids"]).logits[0, answer_start - 1 : -1]
    manual = torch.nn.functional.cross_entropy(logits, single["input_ids"][0, answer_start:])
    assert torch.allclose(loss, manual, atol=1e-5)


@pytest.mark.slow  # trains two runs
def test_the_number_loss_trains_other_weights_is_recorded_and_leaves_the_validation_loss(data, tmp_path):
def _weighted_example(weight: float):
    frames = varied_frames(3)
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))
    examples = [build_chat(f, PromptEncoder(PromptConfig(system_variant="short"))) for f in frames[:2]]
    return tokenizer, examples, [tokenize_example(tokenizer, e, meta_action_weight=weight) for e in examples]


def test_the_meta_action_weight_falls_on_the_meta_action_line_alone():
    tokenizer, examples, (features, _) = _weighted_example(4.0)
    assert tokenize_example(tokenizer, examples[0]).loss_weights is None  # unweighted: as before
    weights = np.array(features.loss_weights)
    labels = np.array(features.labels)
    assert len(weights) == len(features.input_ids)
    assert (weights[labels == IGNORE_INDEX] == 0).all()  # the prompt
    heavy = [token for token, w in zip(features.input_ids, weights) if w == 4.0]
    meta_line = next(line for line in examples[0].assistant.splitlines() if line.startswith("Meta Action:"))
    assert tokenizer.decode(heavy).strip() == meta_line
    light = (weights == 1.0) & (labels != IGNORE_INDEX)
    assert light.sum() == (labels != IGNORE_INDEX).sum() - len(heavy)  # the thoughts, trajectory and end token
    assert weights[-1] == 1.0


def test_the_weighted_loss_is_the_trainers_at_weight_1_and_scales_the_meta_action_tokens():
    import torch

    tokenizer, _, weighted = _weighted_example(4.0)
    batch = collate(tokenizer.pad_token_id)([vars(f) for f in weighted])
    weights = batch.pop("loss_weights")
    assert (weights[batch["attention_mask"] == 0] == 0).all()  # padding weighs nothing
    model = build_embedded_model(TINY_MODEL, tokenizer).eval()
    logits = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits.detach().requires_grad_()
    with torch.no_grad():
        trainer_loss = model(**batch).loss
    unit = torch.where(weights > 0, torch.ones_like(weights), weights)
    assert torch.allclose(weighted_token_loss(logits, batch["labels"], unit), trainer_loss, atol=1e-5)

    # Each token's gradient is its weight times its unweighted one.
    weighted_token_loss(logits, batch["labels"], weights).backward()
    heavy_grad = logits.grad.clone()
    logits.grad = None
    weighted_token_loss(logits, batch["labels"], unit).backward()
    scale = weights[:, 1:].unsqueeze(-1)
    assert torch.allclose(heavy_grad[:, :-1], logits.grad[:, :-1] * scale, atol=1e-7)
    assert (scale == 4.0).sum() > 0
    assert torch.allclose(weighted_token_loss(logits, batch["labels"], weights, num_items_in_batch=10) * 10,
                          weighted_token_loss(logits, batch["labels"], weights) * (batch["labels"][:, 1:] != IGNORE_INDEX).sum())


@pytest.mark.slow  # trains two runs
@pytest.mark.parametrize("setting, plain_value, heavy_value", [("meta_action_weight", 1.0, 5.0), ("number_loss_weight", 0.0, 5.0)])
def test_a_train_loss_option_trains_other_weights_records_it_and_leaves_the_validation_loss(
    setting, plain_value, heavy_value, data, tmp_path
):
def _record_settings(run_dir: Path, **settings) -> None:
    """Write ``settings`` into the prompt and training settings of a run's config.json, as an
    earlier gptdriver recorded the settings it had."""
    path = run_dir / "config.json"
    saved = json.loads(path.read_text())
    saved["prompt"].update(settings)
    saved["training"].update(settings)
    path.write_text(json.dumps(saved))


@pytest.mark.slow  # trains
def test_a_run_recording_retired_settings_at_their_fixed_values_plans_and_resumes(data, tmp_path):
    out = tmp_path / "run"
    train_language_model(data, out, replace(TINY, max_steps=1, evaluations=1))
    _record_settings(out, answer_offsets=False, acceleration_hint=False, decimals=2, meta_action_weight=1.0)
    assert "answer_offsets" not in read_run_config(out).prompt
    load_language_planner(out, batch_size=2)
    resumed = train_language_model(data, out, replace(TINY, max_steps=2, evaluations=1))
    assert resumed.resumed_from and resumed.metrics["steps"] == 2


@pytest.mark.parametrize(
    "setting, value", [("answer_offsets", True), ("acceleration_hint", True), ("decimals", 1), ("meta_action_weight", 5.0)]
)
def test_a_run_trained_with_a_retired_setting_is_a_one_line_error(trained, tmp_path, setting, value):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(trained.run_dir, out)
    _record_settings(out, **{setting: value})
    with pytest.raises(GptDriverError, match=rf"config.json: {setting} is {value!r}, a setting gptdriver retired") as error:
        load_language_planner(out)
    assert "\n" not in str(error.value) and "docs/results.md" in str(error.value)


def test_the_shipped_checkpoint_config_still_reads():
    from gptdriver.planners.lm import run as runs

    config = runs.read_run_config(runs.packaged_embedded_dir())
    encoder = PromptEncoder(config.prompt_config(runs.packaged_embedded_dir()))
    assert config.status == "done" and encoder.config.motion_hint and encoder.config.system_variant == "short"
    assert not set(runs.RETIRED_SETTINGS) & (set(config.prompt) | set(config.training))


@pytest.mark.slow  # trains
def test_init_from_starts_from_a_finished_run(trained, data, tmp_path):
    import torch
    from transformers import AutoModelForCausalLM

    config = replace(TINY, init_from=str(trained.run_dir), number_split="digits", max_steps=1, evaluations=1, learning_rate=1e-12)
    train_language_model(data, tmp_path / "run", config)
    before = AutoModelForCausalLM.from_pretrained(trained.run_dir / "model")
    after = AutoModelForCausalLM.from_pretrained(tmp_path / "run" / "model")
    # A negligible learning rate: the weights are the starting run's, and so is the tokenizer.
    for (name, a), b in zip(before.state_dict().items(), after.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), name
    assert (tmp_path / "run" / "model" / "tokenizer.json").read_text() == (trained.run_dir / "model" / "tokenizer.json").read_text()
    assert read_run_config(tmp_path / "run").tokenizer["number_split"] == "paper"  # the starting run's
    with pytest.raises(GptDriverError, match="init_from"):
        TrainingConfig(model="hf:somewhere", init_from=str(trained.run_dir))


@pytest.mark.slow  # trains
def test_fine_tuning_a_trained_embedded_model_defaults_to_a_lower_learning_rate(trained):
    assert TrainingConfig().resolved().learning_rate == 1e-3  # a new model
    assert TrainingConfig(init_from=str(trained.run_dir)).resolved().learning_rate == 3e-4
    assert TrainingConfig(init_from=str(trained.run_dir), learning_rate=1e-3).resolved().learning_rate == 1e-3
    assert TrainingConfig(model="hf:somewhere").resolved().learning_rate == 2e-4  # LoRA


def test_bad_training_inputs_are_user_errors(data, tmp_path):
    with pytest.raises(GptDriverError, match="embedded' or 'hf:PATH"):
        TrainingConfig(model="gpt2")
    with pytest.raises(GptDriverError, match="fraction"):
        TrainingConfig(fraction=0)
    with pytest.raises(GptDriverError, match="--number-loss must be 0 or more"):
        TrainingConfig(number_loss_weight=-0.5)
    not_a_run = tmp_path / "taken"
    not_a_run.mkdir()
    (not_a_run / "notes.txt").write_text("mine")
    with pytest.raises(GptDriverError, match="not a gptdriver run"):
        train_language_model(data, not_a_run, TINY)
    with pytest.raises(GptDriverError, match="no such dataset"):
        train_language_model(tmp_path / "missing", tmp_path / "run", TINY)


_TRAIN_SCRIPT = """
import sys
from dataclasses import replace
sys.path.insert(0, {tests!r})
import torch
from lm_support import TINY_MODEL, TINY_WORD_VOCAB
from gptdriver.planners.lm.training import TrainingConfig, train_language_model
torch.set_num_threads(1)
config = TrainingConfig(max_steps=30, evaluations=3, batch_size=4, eval_frames=2, reasoning=False,
                        embedded=TINY_MODEL, word_vocab_size=TINY_WORD_VOCAB)
result = train_language_model({data!r}, {out!r}, config)
print("resumed from", result.resumed_from)
"""


@pytest.mark.slow
@pytest.mark.timeout(1200)  # a training subprocess, killed, then resumed
def test_training_killed_mid_run_resumes_from_its_last_checkpoint(data, tmp_path):
    """kill -9 while training, then the same command again: it continues and finishes."""
    out = tmp_path / "run"
    script = _TRAIN_SCRIPT.format(tests=str(Path(__file__).parent), data=str(data), out=str(out))
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not list((out / "checkpoints").glob("checkpoint-*/trainer_state.json")):
            assert process.poll() is None and time.monotonic() < deadline, "training ended before a checkpoint"
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
    assert read_run_config(out).status == "training"
    with pytest.raises(GptDriverError, match="not finished"):
        load_language_planner(out)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "resumed from" in result.stdout and "checkpoint-" in result.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == metrics["max_steps"] == 30
    assert (out / "model" / "model.safetensors").exists() and read_run_config(out).status == "done"
