"""Shared pieces of the language-model planner tests: varied hand-made frames, tiny models.

Used by tests/test_lm_*.py. Everything is small enough to train for a few steps in seconds.
"""

from __future__ import annotations

import numpy as np

from gptdriver.dataset import write_dataset
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.lm.embedded import EmbeddedModelConfig
from gptdriver.planners.lm.training import TrainingConfig
from gptdriver.testing import make_frame

TINY_MODEL = EmbeddedModelConfig(hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, max_positions=1024)
TINY_WORD_VOCAB = 320
# A training run of the tiny model that takes seconds: 4 steps, trajectory only, 2 frames planned per evaluation.
TINY_TRAINING = TrainingConfig(
    max_steps=4,
    batch_size=4,
    evaluations=2,
    eval_frames=2,
    reasoning=False,
    embedded=TINY_MODEL,
    word_vocab_size=TINY_WORD_VOCAB,
)
TIMES = 0.5 * np.arange(1, 7)


def tiny_hf_model(tokenizer, family: str = "llama", seed: int = 0, **changes):
    """A random 2-layer Hugging Face causal LM of ``family`` (llama, qwen2) for ``tokenizer``, as
    ``hf:PATH`` loads one; ``changes`` override its config (heads, key-value heads, positions...)."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM

    config_class, model_class = {"llama": (LlamaConfig, LlamaForCausalLM), "qwen2": (Qwen2Config, Qwen2ForCausalLM)}[
        family
    ]
    settings = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=1024,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    torch.manual_seed(seed)
    return model_class(config_class(**{**settings, **changes}))


def varied_frames(count: int, seed: int = 0, scenes: int = 6, prefix: str = "f"):
    """Frames with speeds 0-25 m/s, braking or accelerating, drifting sideways, 0-3 neighbours."""
    rng = np.random.default_rng(seed)
    frames = []
    for index in range(count):
        speed = float(rng.uniform(0.0, 25.0))
        acceleration = float(rng.uniform(-2.0, 2.0))
        forward = np.maximum(speed * TIMES + 0.5 * acceleration * TIMES**2, 0.0)
        sideways = float(rng.uniform(-0.4, 0.4)) * TIMES**2
        objects = [
            {"xy": (float(rng.uniform(-8, 8)), float(rng.uniform(-5, 19))), "velocity": (0.0, float(rng.uniform(0, 5)))}
            for _ in range(int(rng.integers(0, 4)))
        ]
        frames.append(
            make_frame(
                token=f"{prefix}{index:03d}",
                scene_id=f"scene-{index % scenes}",
                speed=speed,
                acceleration=acceleration,
                future=np.column_stack([sideways, forward]),
                objects=objects,
            )
        )
    return frames


def write_varied_dataset(path, count: int = 36, seed: int = 0, scenes: int = 6):
    return write_dataset(path, varied_frames(count, seed, scenes), source="test", seed=seed, val_fraction=0.34)


def corpus(frames, reasoning: bool = True) -> list[str]:
    """The texts a tokenizer for these frames is trained on."""
    encoder = PromptEncoder(PromptConfig(system_variant="short"))
    examples = [build_chat(frame, encoder, reasoning=reasoning) for frame in frames]
    return [text for e in examples for text in (e.system, e.user, e.assistant)]


def decoding_config(sampling=None, **fields) -> DecodingConfig:
    """A DecodingConfig of other ``fields`` and a generation TrajectorySampling (None: greedy), for
    tests that decode with :func:`~gptdriver.planners.lm.generation.decode` the same way."""
    if sampling is not None:
        fields.update(
            samples=sampling.samples,
            temperature=sampling.temperature,
            seed=sampling.seed,
            sample_reasoning=sampling.reasoning,
        )
    return DecodingConfig(**fields)
