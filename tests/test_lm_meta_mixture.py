"""Weighing the meta actions: the belief over every meta action, and answers that mix their trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.language import formatting
from gptdriver.language.chat import ChatPrompt
from gptdriver.language.meta_action import MetaAction, classify_meta_action, every_meta_action
from gptdriver.language.parser import parse_output
from gptdriver.planners.lm import generation, meta_mixture
from gptdriver.planners.lm.embedded import build_embedded_model
from gptdriver.planners.lm.generation import MetaActionWeighing, PrefixCache, TrajectorySampling, WeighedAnswer, decode
from gptdriver.planners.lm.local_backend import LocalBackend
from gptdriver.planners.lm.templates import answer_ids, prompt_ids, shared_prefix_ids, text_ids
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, decoding_config, tiny_hf_model, varied_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

THOUGHTS = "Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects from Prediction: None\n"
FORWARD, LEFT = "MOVE FORWARD WITH A CONSTANT SPEED", "TURN LEFT WITH A CONSTANT SPEED"


def scripted_answer(action: str, value: float) -> str:
    return meta_mixture.continued_answer(THOUGHTS, action) + "\n" + formatting.point_list(np.full((6, 2), value))


@pytest.fixture(scope="module")
def tokenizer():
    texts = corpus(varied_frames(10, seed=3)) + [scripted_answer(FORWARD, 1.0), scripted_answer(LEFT, 3.0)]
    return train_tokenizer(texts, TokenizerConfig(number_split="paper", word_vocab_size=TINY_WORD_VOCAB))


@pytest.fixture(scope="module")
def untrained(tokenizer):
    return build_embedded_model(TINY_MODEL, tokenizer, seed=0).eval()


PROMPTS = [
    ChatPrompt(system="You drive.", user="Plan the next 3 seconds."),
    ChatPrompt(system="You drive.", user="Plan."),
]


@pytest.fixture(scope="module")
def two_minded(tokenizer):
    """A tiny model fitted to answer each prompt with the same thoughts, then MOVE FORWARD (3 of
    5 answers) followed by waypoints at 1.00, or TURN LEFT (2 of 5) followed by waypoints at 3.00."""
    return _fit_two_minded(build_embedded_model(TINY_MODEL, tokenizer, seed=1), tokenizer)


@pytest.fixture(scope="module")
def two_minded_hf(tokenizer):
    """The same answers fitted by a Hugging Face Llama of another shape, as ``hf:PATH`` loads one:
    grouped-query attention (one key-value head for two query heads), untied embeddings."""
    model = tiny_hf_model(tokenizer, seed=2, num_key_value_heads=1, tie_word_embeddings=False)
    return _fit_two_minded(model, tokenizer)


def _fit_two_minded(model, tokenizer):
    import torch

    answers = [scripted_answer(FORWARD, 1.0)] * 3 + [scripted_answer(LEFT, 3.0)] * 2
    rows = []
    for prompt in PROMPTS:
        ids = prompt_ids(tokenizer, prompt)
        for answer in answers:
            target = answer_ids(tokenizer, answer)
            rows.append((ids + target, [-100] * len(ids) + target))
    width = max(len(ids) for ids, _ in rows)
    pad = tokenizer.pad_token_id
    input_ids = torch.tensor([ids + [pad] * (width - len(ids)) for ids, _ in rows])
    labels = torch.tensor([labels + [-100] * (width - len(labels)) for _, labels in rows])
    mask = (torch.arange(width)[None, :] < torch.tensor([len(ids) for ids, _ in rows])[:, None]).long()
    torch.manual_seed(0)
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-2)
    for _ in range(300):
        loss = model(input_ids=input_ids, attention_mask=mask, labels=labels).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model.eval()


def test_every_meta_action_is_distinct_readable_and_covers_the_rules():
    actions = every_meta_action()
    texts = [a.text for a in actions]
    assert len(texts) == len(set(texts)) == 31
    assert all(MetaAction.from_text(text) == action for text, action in zip(texts, actions))
    rng = np.random.default_rng(0)
    history = np.column_stack([np.zeros(5), np.linspace(-8.0, 0.0, 5)])  # 4 m per 0.5 s
    for _ in range(200):
        future = np.cumsum(rng.uniform([-3, -1], [3, 9], size=(6, 2)), axis=0)
        assert classify_meta_action(history, future) in actions


@pytest.mark.parametrize(
    ("probabilities", "expected"),
    [
        ([0.6, 0.3, 0.1], [(0, 0.6), (1, 0.3), (2, 0.1)]),
        ([0.5, 0.46, 0.04], [(0, 0.5 / 0.96), (1, 0.46 / 0.96)]),  # below 5 %: left out, the rest renormalised
        ([0.02, 0.03, 0.95], [(2, 1.0)]),
        ([0.3, 0.3, 0.4], [(2, 0.4), (0, 0.3), (1, 0.3)]),  # best first; ties keep their order
    ],
)
def test_the_likely_actions_are_the_best_ones_renormalised(probabilities, expected):
    belief = meta_mixture.MetaActionBelief(("a", "b", "c"), np.array(probabilities))
    likely = belief.likely()
    assert [action for action, _ in likely] == ["abc"[i] for i, _ in expected]
    assert [weight for _, weight in likely] == pytest.approx([w for _, w in expected])


def test_the_likely_actions_keep_at_most_max_actions_and_always_the_best():
    belief = meta_mixture.MetaActionBelief(tuple("abcdef"), np.full(6, 1 / 6))
    assert [a for a, _ in belief.likely(max_actions=4)] == list("abcd")
    assert belief.likely(min_weight=0.5) == [("a", 1.0)]  # nothing reaches 50 %: the best alone


def test_an_answer_head_is_its_thoughts_and_continues_into_a_parseable_answer():
    text = scripted_answer(LEFT, 2.5)
    head = meta_mixture.answer_head(text)
    assert head == THOUGHTS
    parsed = parse_output(meta_mixture.continued_answer(head, FORWARD) + "\n" + formatting.point_list(np.ones((6, 2))))
    assert parsed.meta_action == FORWARD and np.allclose(parsed.trajectory, 1.0)
    assert meta_mixture.answer_head("Trajectory:\n[(0.00,1.00)]") is None


def test_the_mixed_trajectory_is_the_weighted_mean():
    mixed = meta_mixture.mixed_trajectory([np.zeros((6, 2)), np.full((6, 2), 10.0)], [0.7, 0.3])
    assert mixed.shape == (6, 2) and np.allclose(mixed, 3.0)


def _brute_force_belief(model, tokenizer, prompt, head):
    """Each meta action's probability from full forward passes, no cache, no padding."""
    import torch

    actions = [a.text for a in every_meta_action()]
    sequences = [prompt + text_ids(tokenizer, meta_mixture.continued_answer(head, action)) for action in actions]
    shared = min(next((i for i, (a, b) in enumerate(zip(sequences[0], s)) if a != b), len(s)) for s in sequences[1:])
    scores = []
    with torch.inference_mode():
        for sequence in sequences:
            logits = model(input_ids=torch.tensor([sequence])).logits[0].log_softmax(-1)
            scores.append(sum(float(logits[i - 1, sequence[i]]) for i in range(shared, len(sequence))))
    probabilities = np.exp(np.array(scores) - max(scores))
    return probabilities / probabilities.sum()


def test_the_action_tree_spells_every_continuation_once(tokenizer):
    prompt = prompt_ids(tokenizer, PROMPTS[0])
    tree = meta_mixture.action_tree(tokenizer, prompt, THOUGHTS)
    assert tree.actions == tuple(a.text for a in every_meta_action())
    tails = [sequence[tree.start :] for sequence in tree.sequences]
    assert all(sequence[: tree.start] == tree.sequences[0][: tree.start] for sequence in tree.sequences)
    assert len(set(tails)) == len(tails) and all(tails)
    assert len(tree.tokens) < sum(map(len, tails))  # shared prefixes are nodes once
    assert all(parent < node for node, parent in enumerate(tree.parents))
    for a, tail in enumerate(tails):
        path = np.flatnonzero(tree.paths[a])
        assert tree.tokens[path].tolist() == list(tail)
        assert tree.depths[path].tolist() == list(range(len(tail)))
        assert all(tree.parents[n] == (path[i - 1] if i else -1) for i, n in enumerate(path))


def _weighed(model, tokenizer, prompts, prefix=None, **options):
    backend = LocalBackend(model, tokenizer)
    answers, _ = decode(
        model,
        tokenizer,
        prompts,
        grammar=backend.grammar,
        reasoning=True,
        max_new_tokens=200,
        prefix=prefix,
        prefix_cache=PrefixCache() if prefix else None,
        weighing=MetaActionWeighing(),
        **options,
    )
    return answers


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
@pytest.mark.parametrize("scored_logits", [None, 1])
@pytest.mark.parametrize("with_prefix", [False, True])
def test_the_belief_matches_scoring_each_meta_action_on_its_own(
    two_minded, tokenizer, monkeypatch, scored_logits, with_prefix
):
    """Prompts of different lengths, batched and padded, from the shared prefix's cache or not, all
    trees in one call or one per call: the belief read off the trie over each answer's own cache is
    the one of full passes, one whole sequence at a time."""
    if scored_logits is not None:
        monkeypatch.setattr(generation, "_SCORED_LOGITS", scored_logits)
    prompts = [prompt_ids(tokenizer, p) for p in PROMPTS]
    prefix = shared_prefix_ids(tokenizer, PROMPTS[0].system) if with_prefix else None
    answers = _weighed(two_minded, tokenizer, prompts, prefix)
    for answer, prompt in zip(answers, prompts):
        assert isinstance(answer, WeighedAnswer)
        head = meta_mixture.answer_head(tokenizer.decode(answer.thoughts, skip_special_tokens=True))
        assert head == THOUGHTS
        assert answer.belief.actions == tuple(a.text for a in every_meta_action())
        assert answer.belief.probabilities.sum() == pytest.approx(1.0)
        assert answer.belief.probabilities == pytest.approx(
            _brute_force_belief(two_minded, tokenizer, prompt, head), abs=1e-5
        )
        assert [(a, pytest.approx(w)) for a, w, _ in answer.branches] == answer.belief.likely()


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
def test_the_two_minded_model_believes_what_it_was_fitted_to(two_minded, tokenizer):
    (answer,) = _weighed(two_minded, tokenizer, [prompt_ids(tokenizer, PROMPTS[0])])
    p = dict(zip(answer.belief.actions, answer.belief.probabilities))
    assert p[FORWARD] == pytest.approx(0.6, abs=0.1) and p[LEFT] == pytest.approx(0.4, abs=0.1)
    assert [action for action, _, _ in answer.branches] == [FORWARD, LEFT]
    for action, _, (trajectory,) in answer.branches:  # each branch writes its own action's trajectory
        value = 1.0 if action == FORWARD else 3.0
        assert np.allclose(parse_output(tokenizer.decode(trajectory, skip_special_tokens=True)).trajectory, value)


def _reference_weighed_answers(model, tokenizer, prompts, sampling=None):
    """Weighed answers the slow way, as the decoder wrote them before it reused each answer's cache:
    the thoughts decoded up to "Meta Action:", every meta action scored by full passes, and one
    trajectory decoded from scratch after each likely one, from the whole re-tokenized text."""
    backend = LocalBackend(model, tokenizer, decoding_config(sampling=sampling))
    thoughts, _ = decode(
        model, tokenizer, prompts, grammar=None, reasoning=True, max_new_tokens=200, stop_texts=("Meta Action:",)
    )
    texts = []
    for prompt, ids in zip(prompts, thoughts):
        head = meta_mixture.answer_head(tokenizer.decode(ids, skip_special_tokens=True))
        actions = [a.text for a in every_meta_action()]
        belief = meta_mixture.MetaActionBelief(tuple(actions), _brute_force_belief(model, tokenizer, prompt, head))
        likely = belief.likely()
        continued = [
            prompt + text_ids(tokenizer, meta_mixture.continued_answer(head, a)) + backend.grammar.newline_ids
            for a, _ in likely
        ]
        decoded, _ = decode(
            model, tokenizer, continued, grammar=backend.grammar, reasoning=False, max_new_tokens=200, sampling=sampling
        )
        per_action = len(decoded) // len(likely)
        trajectories = [
            parse_output(backend._joined(decoded[i : i + per_action])[0]).trajectory
            for i in range(0, len(decoded), per_action)
        ]
        mixed = meta_mixture.mixed_trajectory(trajectories, [w for _, w in likely])
        texts.append(meta_mixture.continued_answer(head, likely[0][0]) + "\n" + formatting.point_list(mixed))
    return texts


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
@pytest.mark.parametrize("samples", [1, 3])
@pytest.mark.parametrize("which", ["embedded", "hf"])
def test_weighed_answers_are_the_ones_decoded_from_scratch(two_minded, two_minded_hf, tokenizer, samples, which):
    """Reusing the thoughts' cache for the scoring and the trajectories changes no answer, greedy or
    sampled (each branch's samples are seeded by the same token ids), for the embedded model and a
    Hugging Face model of another shape."""
    model = two_minded if which == "embedded" else two_minded_hf
    sampling = TrajectorySampling(samples, temperature=1.0, seed=5) if samples > 1 else None
    backend = LocalBackend(model, tokenizer, decoding_config(sampling=sampling))
    completions = backend.complete(PROMPTS)
    assert backend.stats.weighed_answers == len(PROMPTS)
    prompts = [prompt_ids(tokenizer, p) for p in PROMPTS]
    assert [c.text for c in completions] == _reference_weighed_answers(model, tokenizer, prompts, sampling)


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
def test_free_text_stops_at_a_stop_text(two_minded, tokenizer):
    prompts = [prompt_ids(tokenizer, p) for p in PROMPTS]
    answers, _ = decode(
        two_minded, tokenizer, prompts, grammar=None, reasoning=True, max_new_tokens=200, stop_texts=("Meta Action:",)
    )
    for ids in answers:
        assert tokenizer.decode(ids, skip_special_tokens=True).rstrip() == THOUGHTS + "Meta Action:"
    with pytest.raises(GptDriverError, match="stop texts"):
        backend = LocalBackend(two_minded, tokenizer)
        decode(
            two_minded, tokenizer, prompts, grammar=backend.grammar, reasoning=True, max_new_tokens=9, stop_texts=("x",)
        )


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
def test_weighed_answers_write_the_belief_weighted_mean_trajectory(two_minded, tokenizer):
    """Greedy follows MOVE FORWARD and writes 1.00 everywhere; weighing the meta actions writes
    about 0.6 x 1.00 + 0.4 x 3.00, exactly the belief's mean of the two trajectories, and the text
    still names the most likely action."""
    weighed_backend = LocalBackend(two_minded, tokenizer)
    weighed = weighed_backend.complete(PROMPTS)
    greedy = LocalBackend(two_minded, tokenizer, decoding_config(weigh_meta_actions=False)).complete(PROMPTS)
    assert weighed_backend.stats.weighed_answers == len(PROMPTS)
    for prompt, weighed_answer, greedy_answer in zip(PROMPTS, weighed, greedy):
        assert greedy_answer.text == scripted_answer(FORWARD, 1.0)
        parsed = parse_output(weighed_answer.text)
        assert parsed.ok and parsed.meta_action == FORWARD
        belief = meta_mixture.MetaActionBelief(
            tuple(a.text for a in every_meta_action()),
            _brute_force_belief(two_minded, tokenizer, prompt_ids(tokenizer, prompt), THOUGHTS),
        )
        expected = sum(w * (1.0 if action == FORWARD else 3.0) for action, w in belief.likely())
        assert 1.4 < expected < 2.2
        assert np.allclose(parsed.trajectory, expected, atol=0.006)  # written with two decimals
        assert weighed_answer.completion_tokens > greedy_answer.completion_tokens  # two trajectories written


def test_answers_without_a_meta_action_are_decoded_as_before(untrained, tokenizer):
    """An untrained model never writes "Meta Action:": weighing changes nothing for it."""
    weighed_backend = LocalBackend(untrained, tokenizer, decoding_config(max_new_tokens=24))
    weighed = weighed_backend.complete(PROMPTS)
    plain = LocalBackend(untrained, tokenizer, decoding_config(max_new_tokens=24, weigh_meta_actions=False)).complete(
        PROMPTS
    )
    assert [c.text for c in weighed] == [c.text for c in plain]
    assert weighed_backend.stats.weighed_answers == 0
    assert all(parse_output(c.text).ok for c in weighed)


def test_weighing_and_sampled_reasoning_are_alternatives(untrained, tokenizer):
    with pytest.raises(GptDriverError, match="choose one"):
        decoding_config(sampling=TrajectorySampling(4, reasoning=True), weigh_meta_actions=True)
    LocalBackend(
        untrained, tokenizer, decoding_config(sampling=TrajectorySampling(4, reasoning=True), weigh_meta_actions=False)
    )


@pytest.mark.slow  # fits a two-minded model (a module fixture of tens of seconds)
@pytest.mark.parametrize("weigh", [True, False])
def test_prompt_lookup_changes_no_answer_and_saves_calls(two_minded, tokenizer, monkeypatch, weigh):
    """Greedy free text checks the tokens prompt lookup proposes (what followed the last earlier
    occurrence of the latest tokens) in one call: the answers are the ones decoded a token a call,
    in fewer calls."""
    drafted = LocalBackend(two_minded, tokenizer, decoding_config(batch_size=1, weigh_meta_actions=weigh))
    with_lookup = [c.text for c in drafted.complete(PROMPTS)]
    monkeypatch.setattr(generation, "_DRAFT_POSITIONS", 0)
    plain = LocalBackend(two_minded, tokenizer, decoding_config(batch_size=1, weigh_meta_actions=weigh))
    assert with_lookup == [c.text for c in plain.complete(PROMPTS)]
    assert drafted.stats.accepted_tokens > 0 and plain.stats.accepted_tokens == 0
    assert drafted.stats.model_calls < plain.stats.model_calls
    assert drafted.stats.chosen_tokens == plain.stats.chosen_tokens
