"""Forks attend to the cache they forked from in place (planners/lm/shared_prefix.py): the same
logits as copying the cache rows, for the embedded model and a grouped-query Llama, without the copies."""

from __future__ import annotations

import pytest
import torch

from gptdriver.language.chat import ChatPrompt
from gptdriver.planners.lm import generation, shared_prefix
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.generation import TrajectorySampling, decode
from gptdriver.planners.lm.local_backend import LocalBackend
from gptdriver.planners.lm.templates import prompt_ids
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, decoding_config, tiny_hf_model, varied_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores


@pytest.fixture(scope="module")
def tokenizer():
    return train_tokenizer(corpus(varied_frames(3)), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))


@pytest.fixture(scope="module", params=["embedded", "grouped-query"])
def model(request, tokenizer):
    if request.param == "embedded":
        return build_embedded_model(TINY_MODEL, tokenizer, seed=0).eval()
    # Two query heads per key-value head, as an hf: Llama may have.
    return tiny_hf_model(tokenizer, seed=3, num_attention_heads=4, tie_word_embeddings=False).eval()


def _attention(mask: torch.Tensor, width: int) -> torch.Tensor:
    """(rows, 1, width, cached + width) boolean: the cached columns ``mask`` shows, causal within the chunk."""
    rows, cached = mask.shape
    within = torch.ones((width, width), dtype=torch.bool).tril().expand(rows, width, width)
    return torch.cat([mask.bool()[:, None, :].expand(rows, width, cached), within], dim=2)[:, None]


def _feed(model, cache, ids, mask, past, trunk=None):
    """Logits of ``ids`` (rows, width) after ``past`` positions whose visible columns ``mask`` holds."""
    positions = torch.arange(past, past + ids.shape[1]).expand(ids.shape[0], -1)
    extra = {} if trunk is None else {"trunk": trunk}
    return model(
        input_ids=ids, attention_mask=_attention(mask, ids.shape[1]), position_ids=positions, cache=cache, **extra
    ).logits


def _logits_through_forks(model, shared: bool) -> list[torch.Tensor]:
    """Prefill three rows (one padded), fork them unevenly (one row three ways, one not at all),
    hide other branches' columns per fork, decode, fork again and drop rows: every call's logits,
    on a trunk (``shared``) or with copied rows."""
    generator = torch.Generator().manual_seed(0)
    vocabulary = model.config.vocab_size
    prompt = torch.randint(vocabulary, (3, 20), generator=generator)
    prompt_mask = torch.ones((3, 20), dtype=torch.long)
    prompt_mask[2, :3] = 0  # left padding
    steps = [torch.randint(vocabulary, (6, width), generator=generator) for width in (1, 3, 1)]
    later = [torch.randint(vocabulary, (4, width), generator=generator) for width in (2, 1)]
    fork, regroup = torch.tensor([0, 0, 1, 2, 2, 2]), torch.tensor([0, 1, 3, 3])
    logits, cache = [], generation.new_cache(model)
    with torch.inference_mode(), shared_prefix.attending(model):
        model(input_ids=prompt, attention_mask=prompt_mask, cache=cache)
        mask, trunk = prompt_mask, None
        if shared:
            assert shared_prefix.supported(model, cache)
            kept = cache.layers[0].keys.data_ptr()
            trunk = shared_prefix.freeze(cache, fork)
            assert trunk.keys[0].data_ptr() == kept and trunk.length == 20  # the trunk is not copied
        else:
            cache.batch_select_indices(fork)
        mask = mask[fork]
        mask[1, 7] = mask[4, 12] = 0  # each fork hides other branches' columns
        past = 20
        for ids in steps:
            logits.append(_feed(model, cache, ids, mask, past, trunk))
            mask = torch.cat([mask, torch.ones(ids.shape, dtype=torch.long)], dim=1)
            past += ids.shape[1]
        cache.batch_select_indices(regroup)
        if trunk is not None:
            trunk.select(regroup)
            assert [layer.keys.shape[-2] for layer in cache.layers] == [5] * len(cache.layers)
        mask = mask[regroup]
        for ids in later:
            logits.append(_feed(model, cache, ids, mask, past, trunk))
            mask = torch.cat([mask, torch.ones(ids.shape, dtype=torch.long)], dim=1)
            past += ids.shape[1]
        assert cache.get_seq_length() == past
    return logits


def test_forks_on_a_trunk_see_what_copied_rows_see(model):
    """The same logits at every call, and the cache rows hold only what was fed after the fork."""
    for shared, copied in zip(_logits_through_forks(model, True), _logits_through_forks(model, False), strict=True):
        torch.testing.assert_close(shared, copied, rtol=1e-5, atol=1e-5)


def test_forks_on_a_trunk_under_bfloat16_autocast(model):
    """Under autocast (a fine-tune's evaluations on a bf16 CPU) queries, cache and trunk differ in
    dtype: the trunk still gives the copied rows' logits, to bfloat16's precision."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        shared, copied = _logits_through_forks(model, True), _logits_through_forks(model, False)
    for a, b in zip(shared, copied, strict=True):
        torch.testing.assert_close(a.float(), b.float(), rtol=0.05, atol=0.05)


def test_sampled_forks_decode_the_same_answers_on_a_trunk(model, tokenizer, monkeypatch):
    """Three sampled trajectories a prompt fork the batch: the same tokens with the trunk as with
    copied rows, and the trunk was used."""
    backend = LocalBackend(model, tokenizer, decoding_config())
    prompts = [
        prompt_ids(tokenizer, ChatPrompt(system="You drive.", user=user)) for user in ("Plan.", "Plan the next 3 s.")
    ]
    frozen, freeze = [], shared_prefix.freeze

    def spied(cache, index):
        frozen.append(len(index))
        return freeze(cache, index)

    def answers():
        decoded, _ = decode(
            model,
            tokenizer,
            prompts,
            grammar=backend.grammar,
            reasoning=False,
            max_new_tokens=50,
            sampling=TrajectorySampling(3, temperature=1.0, seed=4),
        )
        return decoded

    monkeypatch.setattr(shared_prefix, "freeze", spied)
    on_trunk = answers()
    assert frozen == [6]
    monkeypatch.setattr(shared_prefix, "supported", lambda model, cache: False)
    assert answers() == on_trunk and frozen == [6]


def test_the_attention_is_switched_for_sdpa_models_alone_and_restored(model):
    """Decoding leaves the model's attention setting as it found it (nothing saved names ours),
    and a model on another attention keeps it and copies its forks' rows."""
    assert model.config._attn_implementation == "sdpa"
    with shared_prefix.attending(model):
        assert model.config._attn_implementation == shared_prefix.ATTENTION
        assert shared_prefix.supported(model, generation.new_cache(model))
    assert model.config._attn_implementation == "sdpa"
    model.config._attn_implementation = "eager"
    try:
        with shared_prefix.attending(model):
            assert model.config._attn_implementation == "eager"
            assert not shared_prefix.supported(model, generation.new_cache(model))
    finally:
        model.config._attn_implementation = "sdpa"


def test_other_model_families_copy_their_forks_rows(tokenizer):
    """A family whose attention layers were not checked against copied rows keeps copying them."""
    model = tiny_hf_model(tokenizer, family="qwen2", num_key_value_heads=1).eval()
    with shared_prefix.attending(model):
        assert model.config._attn_implementation == shared_prefix.ATTENTION
        assert not shared_prefix.supported(model, generation.new_cache(model))


@pytest.mark.parametrize("fused", [True, False])
def test_each_part_is_a_softmax_with_its_log_sum_exp(fused):
    """The fused CPU kernel and the matrix products (other devices) give one attention and its
    log-sum-exp, masked keys left out."""
    generator = torch.Generator().manual_seed(5)
    query, keys, values = (
        torch.randn(shape, generator=generator) for shape in ((3, 2, 4, 8), (3, 2, 9, 8), (3, 2, 9, 8))
    )
    sees = torch.rand((3, 1, 4, 9), generator=generator) > 0.4
    sees[..., 0] = True
    bias = torch.zeros(sees.shape).masked_fill(~sees, -float("inf"))
    out, lse = shared_prefix._attend(query, keys, values, bias, 0.3, fused=fused)
    scores = (query @ keys.transpose(-1, -2)) * 0.3 + bias
    torch.testing.assert_close(lse, torch.logsumexp(scores, dim=-1))
    torch.testing.assert_close(out, torch.softmax(scores, dim=-1) @ values)
