"""Hugging Face models: a tiny random Llama made here (never downloaded), LoRA or full fine-tuning."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from gptdriver.dataset import load_dataset
from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.run import read_run_config
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from gptdriver.planners.lm.training import TrainingConfig, train_language_model
from gptdriver.planners.spec import load_language_planner
from lm_support import corpus, tiny_hf_model, varied_frames, write_varied_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores


def save_tiny_llama(path, with_chat_template: bool = True):
    """A random 2-layer Llama and a tokenizer trained here, saved as a Hugging Face directory."""
    tokenizer = train_tokenizer(corpus(varied_frames(8)), TokenizerConfig())
    tiny_hf_model(tokenizer, max_position_embeddings=4096).save_pretrained(path)
    tokenizer.save_pretrained(path)
    if not with_chat_template:
        (path / "chat_template.jinja").unlink()
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_varied_dataset(tmp_path_factory.mktemp("hf-data") / "data", count=24)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return save_tiny_llama(tmp_path_factory.mktemp("hf-base") / "tiny-llama")


CONFIG = TrainingConfig(max_steps=3, batch_size=4, evaluations=1, eval_frames=2, reasoning=False)


def plan_val(run_or_spec, data):
    frames = load_dataset(data).split("val")
    planner = load_language_planner(run_or_spec, DecodingConfig(batch_size=8, max_new_tokens=8))
    return planner, planner.plan([f.observation for f in frames])


@pytest.mark.slow  # fine-tunes
def test_lora_fine_tuning_saves_an_adapter_that_plans(base, data, tmp_path):
    result = train_language_model(data, tmp_path / "run", replace(CONFIG, model=f"hf:{base}"))
    model_dir = tmp_path / "run" / "model"
    assert (model_dir / "adapter_config.json").exists() and not (model_dir / "model.safetensors").exists()
    config = read_run_config(tmp_path / "run")
    assert config.adapter and config.model == f"hf:{base}" and config.prompt["system_variant"] == "full"
    assert result.metrics["trainable_parameters"] < result.metrics["parameters"]
    assert json.loads((model_dir / "adapter_config.json").read_text())["r"] == 16
    planner, plans = plan_val(tmp_path / "run", data)
    assert all(p.valid for p in plans) and planner.reasoning is False


@pytest.mark.slow  # fine-tunes
def test_full_fine_tuning_saves_the_whole_model(base, data, tmp_path):
    result = train_language_model(data, tmp_path / "run", replace(CONFIG, model=f"hf:{base}", lora=False))
    assert (tmp_path / "run" / "model" / "model.safetensors").exists()
    assert not read_run_config(tmp_path / "run").adapter
    assert result.metrics["trainable_parameters"] == result.metrics["parameters"]
    _, plans = plan_val(tmp_path / "run", data)
    assert all(p.valid for p in plans)


def test_an_untrained_hub_style_model_plans_directly(base, data):
    planner, plans = plan_val(f"hf:{base}", data)
    assert planner.reasoning is True and all(p.valid for p in plans)
    assert all(np.all(np.abs(p.trajectory) < 100) for p in plans)
    assert planner.proposal_blend is None  # it reads no proposal, so none is blended in
    with pytest.raises(GptDriverError, match="reads no learned proposal"):
        load_language_planner(f"hf:{base}", DecodingConfig(proposal_blend=0.5))


def test_a_tokenizer_without_chat_template_gets_the_plain_one(data, tmp_path):
    bare = save_tiny_llama(tmp_path / "bare", with_chat_template=False)
    with pytest.warns(UserWarning, match="no chat template"):
        train_language_model(data, tmp_path / "run", replace(CONFIG, model=f"hf:{bare}", max_steps=1))
    saved = (tmp_path / "run" / "model" / "chat_template.jinja").read_text()
    assert "Assistant: " in saved


def test_missing_hf_model_is_a_user_error(data, tmp_path):
    with pytest.raises(GptDriverError, match="cannot load"):
        train_language_model(data, tmp_path / "run", replace(CONFIG, model=f"hf:{tmp_path / 'nowhere'}"))
    with pytest.raises(GptDriverError, match="hf:PATH needs a path"):
        load_language_planner("hf:")


def test_loading_a_planning_model_caps_onednn_primitive_cache_unless_the_user_set_it(base, monkeypatch):
    """oneDNN's cache of a primitive per matrix shape held 155-173 MiB of a bfloat16 plan's peak;
    the cap must be in the environment before the model first runs (docs/speed.md)."""
    from gptdriver.planners.lm.run import load_hf_model

    monkeypatch.delenv("ONEDNN_PRIMITIVE_CACHE_CAPACITY", raising=False)
    load_hf_model(str(base), device="cpu", dtype="float32")
    assert os.environ["ONEDNN_PRIMITIVE_CACHE_CAPACITY"] == "8"
    monkeypatch.setenv("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "64")
    load_hf_model(str(base), device="cpu", dtype="float32")
    assert os.environ["ONEDNN_PRIMITIVE_CACHE_CAPACITY"] == "64"
