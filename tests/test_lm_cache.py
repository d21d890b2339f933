"""The decoder's KV cache against transformers' own, on the transformers that pyproject.toml pins.

generation.py subclasses transformers' ``DynamicLayer`` (a buffer with spare room instead of a
concatenation per call). These tests pin what that relies on: the pinned range is the installed
one, ``DynamicCache`` still builds ``DynamicLayer``s for a full-attention model (else the decoder
silently falls back to the slow layer), and every operation the decoder performs on a cache gives
the logits transformers' own layer gives.
"""

from __future__ import annotations

import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
import torch
from packaging.requirements import Requirement

from gptdriver.planners.lm import generation
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, varied_frames

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


@pytest.fixture(scope="module")
def model():
    tokenizer = train_tokenizer(corpus(varied_frames(3)), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))
    return build_embedded_model(TINY_MODEL, tokenizer, seed=0).eval()


def test_the_installed_transformers_is_in_the_range_pyproject_declares():
    dependencies = tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]
    declared = next(Requirement(d) for d in dependencies if Requirement(d).name == "transformers")
    assert declared.specifier.contains(version("transformers")), (
        f"transformers {version('transformers')} is outside the tested range {declared.specifier}: run these "
        "tests and the lm tests on it, then widen the range"
    )


def test_every_layer_of_a_full_attention_model_is_the_growing_layer(model):
    from transformers import DynamicLayer

    cache = generation.new_cache(model)
    assert len(cache.layers) == TINY_MODEL.num_layers
    assert all(isinstance(layer, DynamicLayer) and type(layer) is not DynamicLayer for layer in cache.layers)


def _step(model, cache, ids: torch.Tensor, past: int) -> torch.Tensor:
    """The logits of ``ids`` (B, T) fed after ``past`` cached positions."""
    positions = torch.arange(past, past + ids.shape[1]).expand(ids.shape[0], -1)
    mask = torch.ones((ids.shape[0], past + ids.shape[1]), dtype=torch.long)
    with torch.inference_mode():
        return model(input_ids=ids, attention_mask=mask, position_ids=positions, cache=cache, use_cache=True).logits


def test_the_growing_cache_decodes_exactly_as_transformers_own(model):
    from transformers import DynamicCache

    vocabulary = model.config.vocab_size
    generator = torch.Generator().manual_seed(0)
    ours, theirs = generation.new_cache(model), DynamicCache(config=model.config)

    def both(ids, past):
        mine, reference = _step(model, ours, ids, past), _step(model, theirs, ids, past)
        torch.testing.assert_close(mine, reference, rtol=1e-5, atol=1e-5)
        assert ours.get_seq_length() == theirs.get_seq_length() == past + ids.shape[1]

    # A prefill of two rows, then calls of 1 to 4 tokens that run past the spare room (128
    # positions) twice, so the buffer is regrown with its contents.
    past = 0
    for width in (60, *[1, 4, 3, 2] * 25):
        both(torch.randint(vocabulary, (2, width), generator=generator), past)
        past += width
    assert past > 2 * generation._SPARE_POSITIONS
    # Forking rows (samples share their prompt's cache), dropping finished ones, and dropping
    # the positions of proposals that were not taken.
    for cache in (ours, theirs):
        cache.batch_repeat_interleave(3)
        cache.batch_select_indices(torch.tensor([0, 2, 3, 5]))
        cache.crop(-5)
    past -= 5
    for width in (1, 4, 2):
        both(torch.randint(vocabulary, (4, width), generator=generator), past)
        past += width


def test_the_prefix_cache_hands_out_copies_that_leave_it_as_it_was(model):
    from transformers import DynamicCache

    prefix = torch.randint(model.config.vocab_size, (1, 30), generator=torch.Generator().manual_seed(1))
    kept = generation.PrefixCache()
    first = kept.get(model, prefix[0].tolist(), rows=3)
    _step(model, first, torch.ones((3, 2), dtype=torch.long), 30)  # a batch decodes on its copy
    second = kept.get(model, prefix[0].tolist(), rows=2)
    assert first.get_seq_length() == 32 and second.get_seq_length() == 30
    reference = DynamicCache(config=model.config)
    _step(model, reference, prefix, 0)
    reference.batch_repeat_interleave(2)
    after = torch.full((2, 1), 7, dtype=torch.long)
    expected = _step(model, reference, after, 30)
    torch.testing.assert_close(_step(model, second, after, 30), expected, rtol=1e-5, atol=1e-5)
