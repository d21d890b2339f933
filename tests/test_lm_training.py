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

from gptdriver.dataset import load_dataset, sample_scenes
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.run import read_run_config
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from gptdriver.planners.lm.training import (
    IGNORE_INDEX,
    TrainingConfig,
    collate,
    tokenize_example,
    train_language_model,
)
from gptdriver.planners.spec import load_language_planner
from lm_support import TINY_MODEL, TINY_TRAINING, TINY_WORD_VOCAB, corpus, varied_frames, write_varied_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

TINY = TINY_TRAINING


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
    import torch
    from transformers import AutoModelForCausalLM

    def trained_weights(name: str, value: float, **changes):
        config = replace(
            TINY, reasoning=True, max_steps=3, evaluations=1, eval_frames=1, number_loss_weight=value, **changes
        )
        result = train_language_model(data, tmp_path / name, config)
        return result, AutoModelForCausalLM.from_pretrained(tmp_path / name / "model").state_dict()

    _, plain = trained_weights("plain", 0.0)
    _, plain_again = trained_weights("plain-again", 0.0)
    heavy_run, heavy = trained_weights("heavy", 5.0)
    assert all(torch.equal(plain[k], plain_again[k]) for k in plain)  # seeded: only the option differs below
    assert any(not torch.allclose(plain[k], heavy[k]) for k in plain)
    assert read_run_config(heavy_run.run_dir).training["number_loss_weight"] == 5.0

    # With a negligible learning rate both end with the same model, and the validation loss, the
    # plain cross entropy, scores them alike (the train loss, with the number loss added, is higher).
    still_plain, _ = trained_weights("still-plain", 0.0, learning_rate=1e-12)
    still_heavy, _ = trained_weights("still-heavy", 5.0, learning_rate=1e-12)
    assert still_heavy.metrics["eval_loss"] == pytest.approx(still_plain.metrics["eval_loss"], rel=1e-5)
    assert still_heavy.metrics["train_loss"] > still_plain.metrics["train_loss"] * 1.05


@pytest.mark.slow  # trains
def test_train_save_load_plan_evaluate(trained, data):
    run_dir = trained.run_dir
    assert {p.name for p in run_dir.iterdir()} >= {"config.json", "model", "checkpoints", "logs", "metrics.json"}
    assert (run_dir / "model" / "model.safetensors").exists() and (run_dir / "model" / "tokenizer.json").exists()
    assert any((run_dir / "logs").iterdir())  # TensorBoard events
    config = read_run_config(run_dir)
    assert config.status == "done" and config.reasoning is False and config.prompt["system_variant"] == "short"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["steps"] == 4 and metrics["parameters"] > 0 and metrics["train_tokens_per_second"] > 0
    assert np.isfinite(metrics["eval_loss"]) and np.isfinite(metrics["eval_l2"])

    planner = load_language_planner(run_dir, DecodingConfig(batch_size=4))
    assert planner.reasoning is False  # as trained
    val = load_dataset(data).split("val")
    plans = planner.plan([f.observation for f in val])
    assert all(p.valid for p in plans)  # constrained decoding
    assert all(p.prompt_tokens > 0 and p.completion_tokens > 0 and p.latency_s > 0 for p in plans)
    result = evaluate_plans(val, {p.token: p for p in plans})
    assert result.overall.invalid == 0 and np.isfinite(result.overall.l2["avg"])


@pytest.mark.slow  # trains
def test_fraction_samples_train_scenes(data, tmp_path):
    result = train_language_model(data, tmp_path / "run", replace(TINY, fraction=0.5, max_steps=1, evaluations=1))
    train = load_dataset(data).split("train")
    scenes = set(sample_scenes([f.scene_id for f in train], 0.5, seed=0))
    assert result.metrics["train_frames"] == sum(f.scene_id in scenes for f in train) < len(train)


@pytest.mark.slow  # trains
def test_time_limit_stops_cleanly_and_a_rerun_resumes(data, tmp_path):
    out = tmp_path / "run"
    stopped = train_language_model(data, out, replace(TINY, max_steps=6, evaluations=3, max_minutes=1e-6))
    assert stopped.metrics["stopped_by_time_limit"] and stopped.metrics["steps"] < 6
    # Evaluated where it stopped, though evaluations are due every 2 steps.
    assert stopped.metrics["steps"] % 2 and "eval_loss" in stopped.metrics
    assert read_run_config(out).status == "stopped"
    load_language_planner(out)  # a stopped run is usable
    resumed = train_language_model(data, out, replace(TINY, max_steps=6, evaluations=3))
    assert resumed.resumed_from and resumed.resumed_from.endswith(f"checkpoint-{stopped.metrics['steps']}")
    assert resumed.metrics["steps"] == 6 and read_run_config(out).status == "done"


def test_the_cosine_schedule_is_transformers_cosine():
    import torch
    from transformers import get_cosine_schedule_with_warmup

    from gptdriver.planners.lm.trainer import cosine_factor

    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    reference = get_cosine_schedule_with_warmup(optimizer, num_warmup_steps=4, num_training_steps=40)
    for step in range(41):
        assert cosine_factor(step, 4, 40) == pytest.approx(reference.lr_lambdas[0](step), abs=1e-12)
    assert cosine_factor(55, 4, 40) == 0.0  # past its end it stays at 0 (transformers' rises again)


def test_fitting_the_schedule_ends_it_where_the_time_runs_out():
    from gptdriver.planners.lm.trainer import CosineSchedule

    schedule = CosineSchedule()
    schedule.start(300)
    assert (schedule.warmup_steps, schedule.horizon) == (10, 300)
    assert schedule.fit(step=20, steps_per_second=2.0, seconds_left=50.0) == 20 + 98  # 2 % kept for the save
    assert schedule.fit(step=20, steps_per_second=100.0, seconds_left=50.0) == 300  # never past the run's steps
    assert schedule.fit(step=20, steps_per_second=2.0, seconds_left=-5.0) == 20  # out of time: it ends now
    resumed = CosineSchedule({"steps": 118, "warmup_steps": 10})
    resumed.start(300)
    assert (resumed.warmup_steps, resumed.cap) == (10, 118)  # a resume keeps the fitted schedule


@pytest.mark.slow  # trains
def test_fit_to_time_anneals_by_the_deadline_and_a_resume_keeps_that_end(data, tmp_path, monkeypatch):
    from gptdriver.planners.lm import trainer

    ticks = iter(range(0, 10_000, 10))  # every reading of the clock is 10 s later: a step takes 10 s
    monkeypatch.setattr(trainer, "_clock", lambda: float(next(ticks)))
    out = tmp_path / "run"
    config = replace(TINY, max_steps=30, evaluations=3, max_minutes=1.0, fit_to_time=True)
    fitted = train_language_model(data, out, config)
    # 6 steps fit in the minute; the 2 % margin leaves 5, and the schedule ends there, finished.
    assert fitted.metrics["steps"] == fitted.metrics["schedule_steps"] == 5
    assert not fitted.metrics["stopped_by_time_limit"] and read_run_config(out).status == "done"
    assert json.loads((out / "schedule.json").read_text()) == {"steps": 5, "warmup_steps": 1}
    # Evaluations are due every 10 of the 30 planned steps; the fitted end is evaluated all the same.
    assert [entry["step"] for entry in _trainer_log(out, 5) if "eval_loss" in entry] == [5]
    assert fitted.metrics["eval_loss"] > 0
    rates = [entry["learning_rate"] for entry in _trainer_log(out, 5) if "learning_rate" in entry]
    # Each step's rate along a 5-step cosine: the last step is its smallest, where 30 steps would
    # still be near the peak.
    assert rates == pytest.approx([1e-3 * trainer.cosine_factor(step, 1, 5) for step in range(5)])

    again = train_language_model(data, out, replace(config, max_minutes=None, fit_to_time=False))
    assert again.resumed_from.endswith("checkpoint-5") and again.metrics["steps"] == 5  # not on to 30

    with pytest.raises(GptDriverError, match="give --max-minutes"):
        TrainingConfig(fit_to_time=True)
    train_language_model(data, out, replace(TINY, max_steps=1, evaluations=1), resume=False)
    assert not (out / "schedule.json").exists()  # starting over forgets the fit


def _trainer_log(run_dir: Path, step: int) -> list[dict]:
    state = run_dir / "checkpoints" / f"checkpoint-{step}" / "trainer_state.json"
    return json.loads(state.read_text())["log_history"]


@pytest.mark.slow  # trains
def test_rerunning_a_finished_run_trains_nothing_more(data, tmp_path):
    out = tmp_path / "run"
    first = train_language_model(data, out, replace(TINY, max_steps=2, evaluations=1))
    weights = (out / "model" / "model.safetensors").read_bytes()
    again = train_language_model(data, out, replace(TINY, max_steps=2, evaluations=1))
    assert again.metrics == first.metrics and again.resumed_from.endswith("checkpoint-2")
    assert (out / "model" / "model.safetensors").read_bytes() == weights and read_run_config(out).status == "done"
    longer = train_language_model(data, out, replace(TINY, max_steps=3, evaluations=1))
    assert longer.metrics["steps"] == 3  # asking for more steps still continues it


@pytest.mark.slow  # trains
def test_a_torn_last_checkpoint_is_skipped_on_resume(data, tmp_path):
    out = tmp_path / "run"
    train_language_model(data, out, replace(TINY, max_steps=4, evaluations=2))
    state = out / "checkpoints" / "checkpoint-4" / "trainer_state.json"
    state.write_text(state.read_text()[:40])  # killed while writing the last file of the checkpoint
    resumed = train_language_model(data, out, replace(TINY, max_steps=6, evaluations=3))
    assert resumed.resumed_from.endswith("checkpoint-2") and resumed.metrics["steps"] == 6


@pytest.mark.slow  # trains
def test_resume_refuses_other_settings_and_no_resume_starts_over(data, tmp_path):
    out = tmp_path / "run"
    train_language_model(data, out, replace(TINY, max_steps=1, evaluations=1))
    with pytest.raises(GptDriverError, match="other settings.*reasoning"):
        train_language_model(data, out, replace(TINY, reasoning=True))
    again = train_language_model(data, out, replace(TINY, reasoning=True, max_steps=1, evaluations=1), resume=False)
    assert again.resumed_from is None and read_run_config(out).reasoning is True
    with pytest.raises(GptDriverError, match="other settings.*motion_hint"):
        train_language_model(data, out, replace(TINY, reasoning=True, motion_hint=True))
    with pytest.raises(GptDriverError, match="other settings.*number_loss_weight"):
        train_language_model(data, out, replace(TINY, reasoning=True, number_loss_weight=1.0))


@pytest.mark.slow  # trains
def test_a_run_from_before_the_motion_hint_existed_still_resumes(data, tmp_path):
    from gptdriver.planners.lm import run as runs

    out = tmp_path / "run"
    train_language_model(data, out, replace(TINY, max_steps=1, evaluations=1))
    old = runs.read_run_config(out)
    for key in ("motion_hint", "number_loss_weight"):
        del old.training[key]  # as older gptdrivers wrote it
    runs.write_run_config(out, old)
    resumed = train_language_model(data, out, replace(TINY, max_steps=2, evaluations=1))
    assert resumed.resumed_from and resumed.metrics["steps"] == 2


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
    load_language_planner(out, DecodingConfig(batch_size=2))
    resumed = train_language_model(data, out, replace(TINY, max_steps=2, evaluations=1))
    assert resumed.resumed_from and resumed.metrics["steps"] == 2


@pytest.mark.slow  # trains
@pytest.mark.parametrize(
    "setting, value",
    [("answer_offsets", True), ("acceleration_hint", True), ("decimals", 1), ("meta_action_weight", 5.0)],
)
def test_a_run_trained_with_a_retired_setting_is_a_one_line_error(trained, tmp_path, setting, value):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(trained.run_dir, out)
    _record_settings(out, **{setting: value})
    with pytest.raises(
        GptDriverError, match=rf"config.json: {setting} is {value!r}, a setting gptdriver retired"
    ) as error:
        load_language_planner(out)
    assert "\n" not in str(error.value) and "docs/results.md" in str(error.value)


def test_the_shipped_checkpoint_config_still_reads():
    from gptdriver.planners.lm import run as runs
    from gptdriver.planners.prompt_tools import PromptTools

    run_dir = runs.packaged_embedded_dir()
    config = runs.read_run_config(run_dir)
    prompt_config = config.prompt_config(run_dir)
    encoder = PromptTools.load(run_dir, prompt_config).encoder(prompt_config)  # its saved proposal reads
    assert config.status == "done" and encoder.config.system_variant == "short"
    assert encoder.config.proposal == "context-mlp" and not encoder.config.motion_hint
    assert not set(runs.RETIRED_SETTINGS) & (set(config.prompt) | set(config.training))


@pytest.mark.slow  # trains
def test_init_from_starts_from_a_finished_run(trained, data, tmp_path):
    import torch
    from transformers import AutoModelForCausalLM

    config = replace(
        TINY, init_from=str(trained.run_dir), number_split="digits", max_steps=1, evaluations=1, learning_rate=1e-12
    )
    train_language_model(data, tmp_path / "run", config)
    before = AutoModelForCausalLM.from_pretrained(trained.run_dir / "model")
    after = AutoModelForCausalLM.from_pretrained(tmp_path / "run" / "model")
    # A negligible learning rate: the weights are the starting run's, and so is the tokenizer.
    for (name, a), b in zip(before.state_dict().items(), after.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), name
    assert (tmp_path / "run" / "model" / "tokenizer.json").read_text() == (
        trained.run_dir / "model" / "tokenizer.json"
    ).read_text()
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
    with pytest.raises(GptDriverError, match=r"^training fraction \(--fraction\) must be in \(0, 1\], got 0$"):
        TrainingConfig(fraction=0)
    with pytest.raises(GptDriverError, match=r"^training memory_k \(--memory\) must be 0 or more"):
        TrainingConfig(memory_k=-1)
    with pytest.raises(GptDriverError, match=r"number_loss_weight \(--number-loss\) must be 0 or more"):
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
