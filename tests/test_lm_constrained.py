"""Constrained decoding: the format automaton, batched decoding, and answers that always parse."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import chat_prompt
from gptdriver.language.parser import parse_output
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.lm import generation
from gptdriver.planners.lm.constrained import TrajectoryGrammar
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.generation import PrefixCache, TrajectorySampling, decode
from gptdriver.planners.lm.local_backend import LocalBackend
from gptdriver.planners.lm.templates import prompt_ids, shared_prefix_ids
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, decoding_config, varied_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

ENCODER = PromptEncoder(PromptConfig(system_variant="short"))


@pytest.fixture(scope="module")
def frames():
    return varied_frames(10, seed=3)


@pytest.fixture(scope="module", params=["paper", "digits"])
def tokenizer(request, frames):
    return train_tokenizer(corpus(frames), TokenizerConfig(number_split=request.param, word_vocab_size=TINY_WORD_VOCAB))


@pytest.fixture(scope="module")
def model(tokenizer):
    return build_embedded_model(TINY_MODEL, tokenizer, seed=0).eval()


def ids_of(tokenizer, text):
    return tokenizer(text, add_special_tokens=False)["input_ids"]


def test_paper_grammar_leaves_only_sign_integer_and_decimals_to_the_model(frames):
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(number_split="paper", word_vocab_size=TINY_WORD_VOCAB))
    grammar = TrajectoryGrammar(tokenizer)
    forced, state = grammar.forced(grammar.start())
    assert tokenizer.decode(forced) == "[("
    first = grammar.allowed(state).tolist()
    assert sorted(tokenizer.decode([t]) for t in first) == sorted(["-"] + [str(i) for i in range(100)])
    forced, state = grammar.forced(grammar.advance(state, ids_of(tokenizer, "23")[0]))
    assert tokenizer.decode(forced) == "."  # the decimal point is fixed: no model call
    decimals = grammar.allowed(state).tolist()
    assert sorted(tokenizer.decode([t]) for t in decimals) == [f"{d:02d}" for d in range(100)]
    forced, state = grammar.forced(grammar.advance(state, ids_of(tokenizer, "17")[0]))
    assert tokenizer.decode(forced) == ","
    with pytest.raises(KeyError):  # 100 and beyond are out of the parser's range
        grammar.advance(state, ids_of(tokenizer, "100")[0])


def test_digit_grammar_lets_the_model_end_the_integer_part(frames):
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(number_split="digits", word_vocab_size=TINY_WORD_VOCAB))
    grammar = TrajectoryGrammar(tokenizer)
    _, state = grammar.forced(grammar.start())
    assert sorted(tokenizer.decode([t]) for t in grammar.allowed(state)) == sorted(["-", *"0123456789"])
    after_two = grammar.advance(state, ids_of(tokenizer, "2")[0])
    assert sorted(tokenizer.decode([t]) for t in grammar.allowed(after_two)) == sorted([".", *"0123456789"])
    forced, _ = grammar.forced(grammar.advance(state, ids_of(tokenizer, "0")[0]))
    assert tokenizer.decode(forced) == "."  # no leading zeros: "0" is followed by the point


def test_a_tokenizer_that_cannot_spell_the_pieces_is_refused():
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    raw = Tokenizer(models.BPE(unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.Metaspace(prepend_scheme="always")  # a space before every piece
    raw.decoder = decoders.Metaspace(prepend_scheme="always")
    raw.train_from_iterator(
        ["[(1.00,2.00), (3.00,4.00)] -5.67 89"] * 5,
        trainers.BpeTrainer(vocab_size=100, special_tokens=["<unk>", "</s>"]),
    )
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=raw, eos_token="</s>", unk_token="<unk>")
    with pytest.raises(GptDriverError, match="--no-constrained"):
        TrajectoryGrammar(tokenizer)


@pytest.mark.parametrize("reasoning", [False, True])
def test_untrained_model_always_gives_a_parseable_trajectory(model, tokenizer, frames, reasoning):
    backend = LocalBackend(model, tokenizer, decoding_config(batch_size=4, max_new_tokens=12))
    prompts = [chat_prompt(f.observation, ENCODER, reasoning=reasoning) for f in frames]
    completions = backend.complete(prompts, reasoning=reasoning)
    for completion in completions:
        parsed = parse_output(completion.text)
        assert parsed.ok, completion.text
        assert np.all(np.abs(parsed.trajectory) < 100)
        assert completion.completion_tokens > 0 and completion.latency_s > 0
    if not reasoning:
        assert all(parse_output(c.text, strict=True).ok for c in completions)  # exactly the target format
    # Only the format's choices cost a model call; its fixed tokens ride along.
    assert backend.stats.forced_tokens > 0
    assert backend.stats.model_calls < sum(c.completion_tokens for c in completions)


def test_without_constraints_an_untrained_model_rarely_parses(model, tokenizer, frames):
    prompts = [chat_prompt(f.observation, ENCODER, reasoning=False) for f in frames]
    free = LocalBackend(model, tokenizer, decoding_config(constrained=False, max_new_tokens=40)).complete(
        prompts, reasoning=False
    )
    constrained = LocalBackend(model, tokenizer, decoding_config(max_new_tokens=40)).complete(prompts, reasoning=False)
    free_valid = np.mean([parse_output(c.text).ok for c in free])
    constrained_valid = np.mean([parse_output(c.text).ok for c in constrained])
    assert constrained_valid == 1.0 and free_valid < constrained_valid


@pytest.mark.parametrize("reasoning", [False, True])
def test_batched_decoding_matches_one_prompt_at_a_time(model, tokenizer, frames, reasoning):
    """Left padding, ragged chunks, rows leaving the batch and the shared prefix change nothing."""
    grammar = TrajectoryGrammar(tokenizer)
    prompts = [prompt_ids(tokenizer, chat_prompt(f.observation, ENCODER, reasoning=reasoning)) for f in frames[:5]]
    assert len({len(p) for p in prompts}) > 1  # different lengths: padding is exercised
    options = dict(grammar=grammar, reasoning=reasoning, max_new_tokens=10)
    alone = [decode(model, tokenizer, [p], **options)[0][0] for p in prompts]
    batched, stats = decode(model, tokenizer, prompts, **options)
    prefix = shared_prefix_ids(tokenizer, ENCODER.system_message(reasoning=reasoning))
    cache = PrefixCache()
    shared, shared_stats = decode(model, tokenizer, prompts, prefix=prefix, prefix_cache=cache, **options)
    again, _ = decode(model, tokenizer, prompts, prefix=prefix, prefix_cache=cache, **options)  # cache reused
    assert batched == alone and shared == alone and again == alone
    assert shared_stats.fed_tokens < stats.fed_tokens  # the prefix was not fed again
    # One prompt: every model call makes one choice, except the choices prompt lookup had proposed
    # and fed already; choices + forced tokens are the answer.
    answer, single = decode(model, tokenizer, prompts[:1], **options)
    assert single.model_calls + single.accepted_tokens == single.chosen_tokens
    written = single.chosen_tokens + single.forced_tokens
    # A free-text token that met the end token (or the budget) is dropped for the forced header.
    dropped = written - len(answer[0])
    assert dropped == 0 if not reasoning else dropped in (0, 1)


def test_prompt_lookup_proposals_change_no_free_text(model, tokenizer, frames, monkeypatch):
    """Proposed tokens that the model does not choose are dropped from the cache: batched free text
    with proposals is the text decoded without them, for every row."""
    prompts = [prompt_ids(tokenizer, chat_prompt(f.observation, ENCODER, reasoning=True)) for f in frames[:4]]
    options = dict(grammar=TrajectoryGrammar(tokenizer), reasoning=True, max_new_tokens=24)
    drafted, stats = decode(model, tokenizer, prompts, **options)
    monkeypatch.setattr(generation, "_DRAFT_POSITIONS", 0)
    plain, plain_stats = decode(model, tokenizer, prompts, **options)
    assert drafted == plain
    assert plain_stats.accepted_tokens == 0 and stats.fed_tokens > plain_stats.fed_tokens  # proposals were fed


def test_long_prompts_get_less_free_text_or_an_error(model, tokenizer, frames):
    prompt = chat_prompt(frames[0].observation, ENCODER)
    length = len(prompt_ids(tokenizer, prompt))
    backend = LocalBackend(model, tokenizer, decoding_config(max_new_tokens=TINY_MODEL.max_positions))
    # The free text shrinks to what fits; the trajectory still gets its room.
    completion = backend.complete([prompt], reasoning=True)[0]
    assert completion.error is None and parse_output(completion.text).ok
    assert length + completion.completion_tokens <= TINY_MODEL.max_positions
    model.config.max_position_embeddings = length + 10  # no room for a trajectory
    try:
        completion = backend.complete([prompt], reasoning=True)[0]
    finally:
        model.config.max_position_embeddings = TINY_MODEL.max_positions
    assert completion.error and completion.error.startswith("prompt_too_long") and completion.text == ""


@pytest.mark.parametrize("reasoning", [False, True])
def test_sampled_trajectories_share_the_greedy_reasoning_and_its_cache(model, tokenizer, frames, reasoning):
    grammar = TrajectoryGrammar(tokenizer)
    prompts = [prompt_ids(tokenizer, chat_prompt(f.observation, ENCODER, reasoning=reasoning)) for f in frames[:3]]
    options = dict(grammar=grammar, reasoning=reasoning, max_new_tokens=10)
    sampling = TrajectorySampling(samples=4, temperature=1.0, seed=7)
    greedy, greedy_stats = decode(model, tokenizer, prompts, **options)
    sampled, stats = decode(model, tokenizer, prompts, sampling=sampling, **options)
    assert len(sampled) == 4 * len(prompts)
    header = "Trajectory:"
    for p, answer in enumerate(greedy):
        group = [tokenizer.decode(ids) for ids in sampled[4 * p : 4 * p + 4]]
        reasoning_text = tokenizer.decode(answer).rpartition(header)[0]
        assert all(text.rpartition(header)[0] == reasoning_text for text in group)
        assert all(parse_output(text).ok for text in group)
    # An untrained model at temperature 1 spreads its choices: the samples differ.
    assert len({tuple(ids) for ids in sampled}) > len(prompts)
    # The samples fork the cache at the trajectory instead of feeding each prompt 4 times.
    replicated, replicated_stats = decode(model, tokenizer, [p for p in prompts for _ in range(4)], **options)
    assert stats.fed_tokens < replicated_stats.fed_tokens
    # Seeded by the prompt, not the batch: one prompt alone samples the same trajectories.
    assert decode(model, tokenizer, prompts[1:2], sampling=sampling, **options)[0] == sampled[4:8]
    other_seed = decode(model, tokenizer, prompts, sampling=TrajectorySampling(4, 1.0, seed=8), **options)[0]
    assert other_seed != sampled


def test_sampled_reasoning_forks_after_the_prompt(model, tokenizer, frames):
    grammar = TrajectoryGrammar(tokenizer)
    prompts = [prompt_ids(tokenizer, chat_prompt(f.observation, ENCODER)) for f in frames[:3]]
    options = dict(grammar=grammar, reasoning=True, max_new_tokens=10)
    sampling = TrajectorySampling(samples=4, temperature=1.0, seed=7, reasoning=True)
    sampled, stats = decode(model, tokenizer, prompts, sampling=sampling, **options)
    assert len(sampled) == 4 * len(prompts)
    texts = [tokenizer.decode(ids) for ids in sampled]
    assert all(parse_output(text).ok for text in texts)
    # Each sample writes its own reasoning: an untrained model at temperature 1 writes different ones.
    for p in range(len(prompts)):
        reasonings = {text.rpartition("Trajectory:")[0] for text in texts[4 * p : 4 * p + 4]}
        assert len(reasonings) > 1
    # The prompt is fed once and its cache copied, not fed four times.
    _, replicated = decode(model, tokenizer, [p for p in prompts for _ in range(4)], **options)
    assert stats.fed_tokens < replicated.fed_tokens
    # Seeded by the prompt: one prompt alone samples the same answers.
    assert decode(model, tokenizer, prompts[1:2], sampling=sampling, **options)[0] == sampled[4:8]


def test_the_backend_answers_with_the_median_of_its_samples(model, tokenizer, frames):
    from gptdriver.language.consensus import median_trajectory

    sampling = TrajectorySampling(samples=5, temperature=1.0, seed=0)
    prompts = [chat_prompt(f.observation, ENCODER) for f in frames[:2]]
    completions = LocalBackend(model, tokenizer, decoding_config(max_new_tokens=10, sampling=sampling)).complete(
        prompts
    )
    options = dict(grammar=TrajectoryGrammar(tokenizer), reasoning=True, max_new_tokens=10, sampling=sampling)
    for prompt, completion in zip(prompts, completions, strict=True):
        samples = decode(model, tokenizer, [prompt_ids(tokenizer, prompt)], **options)[0]
        trajectories = [parse_output(tokenizer.decode(ids, skip_special_tokens=True)).trajectory for ids in samples]
        np.testing.assert_allclose(
            parse_output(completion.text).trajectory, np.round(median_trajectory(trajectories), 2)
        )
        # The reasoning was written once: the tokens count it once.
        assert len(samples[0]) < completion.completion_tokens < sum(len(ids) for ids in samples)
    with pytest.raises(GptDriverError, match="constrained"):
        LocalBackend(model, tokenizer, decoding_config(constrained=False, sampling=sampling))
    for bad in (dict(samples=0), dict(temperature=0.0)):
        with pytest.raises(GptDriverError):
            TrajectorySampling(**bad)


# -- consistent numbers ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_tokenizer(frames):
    return train_tokenizer(corpus(frames), TokenizerConfig(number_split="paper", word_vocab_size=TINY_WORD_VOCAB))


def _choice_probabilities(grammar, tokenizer, state, weights: dict[str, float]):
    """Probabilities aligned with ``grammar.allowed(state)``: ``weights`` by token text, the rest tiny."""
    allowed = grammar.allowed(state)
    texts = [tokenizer.decode([t]) for t in allowed.tolist()]
    p = np.array([weights.get(text, 1e-4) for text in texts])
    return allowed, p / p.sum()


def _token(tokenizer, text):
    (token,) = ids_of(tokenizer, text)
    return token


def test_a_split_integer_keeps_the_decimals_near_the_boundary(paper_tokenizer):
    grammar = TrajectoryGrammar(paper_tokenizer)
    _, state = grammar.forced(grammar.start())  # at the first number: sign or integer
    allowed, p = _choice_probabilities(grammar, paper_tokenizer, state, {"9": 0.72, "8": 0.26})
    nine = _token(paper_tokenizer, "9")
    window = grammar.split_window(state, allowed, p, nine)
    assert window == pytest.approx((8.495, 9.495))
    _, decimals_state = grammar.forced(grammar.advance(state, nine))
    kept = sorted(paper_tokenizer.decode([t]) for t in grammar.allowed(decimals_state, window))
    assert kept == [f"{d:02d}" for d in range(50)]
    # Chosen the other way, "8" keeps the upper half: 8.50 .. 8.99.
    eight = _token(paper_tokenizer, "8")
    low = grammar.split_window(state, allowed, p, eight)
    _, decimals_state = grammar.forced(grammar.advance(state, eight))
    assert sorted(paper_tokenizer.decode([t]) for t in grammar.allowed(decimals_state, low)) == [
        f"{d}" for d in range(50, 100)
    ]


def test_a_split_between_plus_and_minus_zero_keeps_the_value_near_zero(paper_tokenizer):
    grammar = TrajectoryGrammar(paper_tokenizer)
    _, state = grammar.forced(grammar.start())
    allowed, p = _choice_probabilities(grammar, paper_tokenizer, state, {"0": 0.55, "-": 0.4})
    minus = _token(paper_tokenizer, "-")
    window = grammar.split_window(state, allowed, p, minus)
    assert window == pytest.approx((-0.5, 0.5))
    _, integer_state = grammar.forced(grammar.advance(state, minus))
    assert [paper_tokenizer.decode([t]) for t in grammar.allowed(integer_state, window)] == ["0"]


@pytest.mark.parametrize(
    "weights",
    [
        {"9": 0.95, "8": 0.04},  # the neighbour keeps too little
        {"9": 0.6, "8": 0.2, "10": 0.15},  # both neighbours: wide, not leaning
        {"9": 0.6, "3": 0.3},  # not adjacent
    ],
)
def test_no_window_without_a_one_sided_split(paper_tokenizer, weights):
    grammar = TrajectoryGrammar(paper_tokenizer)
    _, state = grammar.forced(grammar.start())
    allowed, p = _choice_probabilities(grammar, paper_tokenizer, state, weights)
    assert grammar.split_window(state, allowed, p, _token(paper_tokenizer, "9")) is None


def test_no_window_where_buckets_overlap(frames):
    """With one token per digit, "1" starts 1.xx and 1x.xx alike: there is no boundary to keep to."""
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(number_split="digits", word_vocab_size=TINY_WORD_VOCAB))
    grammar = TrajectoryGrammar(tokenizer)
    _, state = grammar.forced(grammar.start())
    allowed, p = _choice_probabilities(grammar, tokenizer, state, {"1": 0.6, "2": 0.35})
    one = _token(tokenizer, "1")
    assert grammar.split_window(state, allowed, p, one) is None
    # After that "1", "." (1.xx) and "0" (10.xx) are next to each other in order but do not touch.
    after_one = grammar.advance(state, one)
    allowed, p = _choice_probabilities(grammar, tokenizer, after_one, {".": 0.6, "0": 0.35})
    assert grammar.split_window(after_one, allowed, p, _token(tokenizer, ".")) is None
    # Its tenths do touch: 1.0x against 1.1x keeps the hundredths near 1.10.
    _, tenths = grammar.forced(grammar.advance(after_one, _token(tokenizer, ".")))
    allowed, p = _choice_probabilities(grammar, tokenizer, tenths, {"1": 0.6, "0": 0.35})
    assert grammar.split_window(tenths, allowed, p, _token(tokenizer, "1")) == pytest.approx((1.045, 1.145))


@pytest.mark.parametrize("samples", [1, 4])
def test_decoding_with_consistent_numbers_writes_the_boundary_value(paper_tokenizer, frames, samples):
    """A model whose decimals ignore its integer, as the embedded model's do: it prefers "8" to
    "9" (about 2.7 to 1) and then "03" whatever came before. Plain decoding writes 8.03; consistent
    numbers write 8.93, its best decimals near the 8/9 boundary the model leaned to."""
    import torch

    model = build_embedded_model(TINY_MODEL, paper_tokenizer, seed=0).eval()
    bias = torch.zeros(model.config.vocab_size)
    # "93" is an integer token too, but no neighbour of "8": it does not disturb the 8/9 split.
    for text, value in {"8": 100.0, "9": 99.0, "03": 100.0, "93": 99.5}.items():
        bias[_token(paper_tokenizer, text)] = value
    model.lm_head.register_forward_hook(lambda module, inputs, output: output + bias)
    prompts = [chat_prompt(f.observation, ENCODER, reasoning=False) for f in frames[:3]]
    sampling = TrajectorySampling(samples, temperature=0.05) if samples > 1 else None

    def trajectories(consistent):
        # Mode numbers: "93" holds 30 % above "9", so a median would look past the 8/9 split.
        backend = LocalBackend(
            model,
            paper_tokenizer,
            decoding_config(sampling=sampling, consistent_numbers=consistent, median_numbers=False),
        )
        return [parse_output(c.text).trajectory for c in backend.complete(prompts, reasoning=False)], backend.stats

    plain, plain_stats = trajectories(False)
    consistent, stats = trajectories(True)
    assert all(np.allclose(t, 8.03) for t in plain) and plain_stats.windowed_numbers == 0, plain
    assert all(np.allclose(t, 8.93) for t in consistent), consistent
    assert stats.windowed_numbers == 12 * len(prompts) * samples


@pytest.mark.parametrize(
    ("weights", "median"),
    [
        ({"8": 0.4, "9": 0.3, "12": 0.3}, "9"),  # the mode is 8; half the belief lies at 9 or below
        ({"-": 0.45, "0": 0.1, "1": 0.45}, "0"),  # split between signs: the median is near zero
        ({"3": 0.9, "4": 0.1}, "3"),  # a confident bucket is its own median
    ],
)
def test_the_median_choice_is_the_bucket_where_half_the_belief_is_reached(paper_tokenizer, weights, median):
    grammar = TrajectoryGrammar(paper_tokenizer)
    _, state = grammar.forced(grammar.start())
    allowed, p = _choice_probabilities(grammar, paper_tokenizer, state, weights)
    assert int(allowed[grammar.median_choice(state, allowed, p)]) == _token(paper_tokenizer, median)


def test_the_median_choice_orders_negative_buckets_by_value(paper_tokenizer):
    """After "-", "-5" (-5.99 .. -5.00) comes before "-2": the median of -5 (0.3), -3 (0.3) and
    -2 (0.4) is -3, though a token-id order would put them otherwise."""
    grammar = TrajectoryGrammar(paper_tokenizer)
    _, state = grammar.forced(grammar.start())
    _, negative = grammar.forced(grammar.advance(state, _token(paper_tokenizer, "-")))
    allowed, p = _choice_probabilities(grammar, paper_tokenizer, negative, {"5": 0.3, "3": 0.3, "2": 0.4})
    assert int(allowed[grammar.median_choice(negative, allowed, p)]) == _token(paper_tokenizer, "3")


def test_no_median_choice_where_buckets_overlap(frames):
    tokenizer = train_tokenizer(corpus(frames), TokenizerConfig(number_split="digits", word_vocab_size=TINY_WORD_VOCAB))
    grammar = TrajectoryGrammar(tokenizer)
    _, state = grammar.forced(grammar.start())
    allowed, p = _choice_probabilities(grammar, tokenizer, state, {"1": 0.6, "2": 0.35})
    assert grammar.median_choice(state, allowed, p) is None


@pytest.mark.slow  # decodes with the shipped checkpoint or trains
def test_median_numbers_write_the_median_of_a_wide_belief(paper_tokenizer, frames):
    """A model that puts 40 % on "8", 30 % on "9" and 30 % on "12", then "03": its most likely
    integer is 8, but half its belief lies at 9 or above. Mode decoding writes 8.03, median
    decoding 9.03; sampled rows are left to their draws."""
    import torch

    model = build_embedded_model(TINY_MODEL, paper_tokenizer, seed=0).eval()
    bias = torch.zeros(model.config.vocab_size)
    for text, value in {"8": 100.0, "9": 100 + np.log(0.75), "12": 100 + np.log(0.75), "03": 101.0}.items():
        bias[_token(paper_tokenizer, text)] = value
    model.lm_head.register_forward_hook(lambda module, inputs, output: output + bias)
    prompts = [chat_prompt(f.observation, ENCODER, reasoning=False) for f in frames[:3]]

    def trajectories(median, sampling=None):
        backend = LocalBackend(
            model, paper_tokenizer, decoding_config(consistent_numbers=False, median_numbers=median, sampling=sampling)
        )
        return [parse_output(c.text).trajectory for c in backend.complete(prompts, reasoning=False)]

    assert all(np.allclose(t, 8.03) for t in trajectories(False))
    assert all(np.allclose(t, 9.03) for t in trajectories(True))
    # Sampled rows keep to their draws: the same seeds give the same samples either way.
    sampling = TrajectorySampling(4, temperature=1.0)
    assert np.array_equal(np.stack(trajectories(True, sampling)), np.stack(trajectories(False, sampling)))
