"""In-context exemplars: nearest by normalised ego status, seeded random draws, and prompts that carry them."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.experiments.exemplars import InContextPlanner, exemplar_pairs, select_exemplars
from gptdriver.language.chat import build_chat
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.features import ego_features
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.memory import key_scale
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend


def pool_and_queries(n_pool=40, n_queries=9, seed=3):
    rng = np.random.default_rng(seed)

    def frame(token, scene):
        return make_frame(
            token=token,
            scene_id=scene,
            speed=float(rng.uniform(0, 15)),
            acceleration=float(rng.uniform(-2, 2)),
            command=str(rng.choice(["LEFT", "RIGHT", "FORWARD"])),
        )

    pool = [frame(f"p{i}", f"train-{i // 4}") for i in range(n_pool)]
    queries = [frame(f"q{i}", f"val-{i}") for i in range(n_queries)]
    return pool, queries


def standardised(pool, queries):
    mean, spread = key_scale(pool)
    return (pool - mean) / spread, (queries - mean) / spread


def brute_force_nearest(pool, queries, k):
    pool_x, query_x = standardised(
        ego_features([f.observation for f in pool]).astype(np.float64),
        ego_features([q.observation for q in queries]).astype(np.float64),
    )
    distances = np.linalg.norm(query_x[:, None, :] - pool_x[None, :, :], axis=2)
    for row, query in zip(distances, queries):
        row[[p.scene_id == query.scene_id for p in pool]] = np.inf
    return np.array([sorted(range(len(pool)), key=lambda j: (d[j], j))[:k] for d in distances])


def test_nearest_returns_the_truly_nearest_frames_in_order():
    pool, queries = pool_and_queries()
    chosen = select_exemplars([q.observation for q in queries], pool, 5, "nearest")
    assert chosen.shape == (9, 5)
    np.testing.assert_array_equal(chosen, brute_force_nearest(pool, queries, 5))


def selection_before_the_index(queries, pool, k):
    """The nearest selection as it was before it used the memory's index: one (queries, pool) block
    of squared distances |q|^2 + |p|^2 - 2 q.p, argpartition, then ordered with ties by pool index."""
    scene_codes = {
        scene: code for code, scene in enumerate(sorted({f.scene_id for f in pool} | {q.scene_id for q in queries}))
    }
    pool_scenes = np.array([scene_codes[f.scene_id] for f in pool])
    query_scenes = np.array([scene_codes[q.scene_id] for q in queries])
    pool_x, query_x = standardised(
        ego_features([f.observation for f in pool]).astype(np.float64), ego_features(queries).astype(np.float64)
    )
    distances = (
        np.einsum("nd,nd->n", query_x, query_x)[:, None]
        + np.einsum("md,md->m", pool_x, pool_x)[None, :]
        - 2.0 * query_x @ pool_x.T
    )
    distances = np.maximum(distances, 0.0)
    distances[query_scenes[:, None] == pool_scenes[None, :]] = np.inf
    candidates = np.argpartition(distances, k - 1, axis=1)[:, :k]
    rows = np.arange(len(queries))[:, None]
    order = np.lexsort((candidates, distances[rows, candidates]), axis=1)
    return candidates[rows, order][:, :k]


def test_nearest_selects_as_before_it_used_the_memory_index():
    # 120 train frames in 30 scenes, queried by 20 val frames and by the train frames themselves.
    pool, queries = pool_and_queries(n_pool=120, n_queries=20, seed=11)
    for asking in ([q.observation for q in queries], [f.observation for f in pool]):
        for k in (1, 4, 16):
            np.testing.assert_array_equal(
                select_exemplars(asking, pool, k), selection_before_the_index(asking, pool, k)
            )


def test_exact_ties_go_to_the_earlier_pool_frame():
    # Stationary frames share one key to the bit. The index breaks their ties by pool order, as
    # documented (the block formula above let BLAS rounding decide between such twins).
    pool = [make_frame(token=f"still{i}", scene_id=f"s{i}", speed=0.0) for i in range(6)] + [
        make_frame(token="moving", scene_id="m", speed=9.0)
    ]
    chosen = select_exemplars([make_frame(token="q", scene_id="s2", speed=0.0).observation], pool, 4)
    assert chosen.tolist() == [[0, 1, 3, 4]]


def test_nearest_normalises_features_so_no_one_feature_dominates():
    # Speeds spread over 0..20 m/s, accelerations over +-0.1 m/s^2: a 0.1 m/s^2 difference is large
    # for this pool, a 0.6 m/s one small. Raw distances would rank them the other way round.
    fillers = [
        make_frame(token=f"f{i}", scene_id=f"f{i}", speed=float(i), acceleration=0.1 * (-1) ** i) for i in range(21)
    ]
    other_acceleration = make_frame(token="other-acceleration", scene_id="a", speed=10.0, acceleration=0.1)
    other_speed = make_frame(token="other-speed", scene_id="b", speed=10.6, acceleration=0.0)
    pool = [*fillers, other_acceleration, other_speed]
    query = make_frame(token="q", scene_id="val", speed=10.0, acceleration=0.0)
    raw = np.linalg.norm(ego_features([f.observation for f in pool]) - ego_features([query.observation]), axis=1)
    assert raw[-2] < raw[-1]  # unnormalised, the acceleration difference would hardly count
    chosen = select_exemplars([query.observation], pool, 1, "nearest")
    assert pool[chosen[0, 0]].token == "other-speed"


def test_nearest_never_picks_frames_of_the_query_scene():
    twin = make_frame(token="twin", scene_id="shared", speed=7.0)
    pool = [twin, make_frame(token="other", scene_id="x", speed=3.0), make_frame(token="far", scene_id="y", speed=14.0)]
    query = make_frame(token="q", scene_id="shared", speed=7.0)
    chosen = select_exemplars([query.observation], pool, 2, "nearest")
    assert 0 not in chosen[0]


def test_random_is_seeded_distinct_and_independent_of_order():
    pool, queries = pool_and_queries()
    observations = [q.observation for q in queries]
    first = select_exemplars(observations, pool, 4, "random", seed=7)
    assert (first == select_exemplars(observations, pool, 4, "random", seed=7)).all()
    assert not (first == select_exemplars(observations, pool, 4, "random", seed=8)).all()
    assert all(len(set(row)) == 4 for row in first)
    # A resumed run plans the remaining frames alone: each frame keeps its exemplars.
    np.testing.assert_array_equal(select_exemplars(observations[5:], pool, 4, "random", seed=7), first[5:])


def test_selection_errors():
    pool, queries = pool_and_queries(n_pool=3)
    observations = [q.observation for q in queries]
    with pytest.raises(GptDriverError, match="fewer than k=4"):
        select_exemplars(observations, pool, 4)
    with pytest.raises(GptDriverError, match="nearest or random"):
        select_exemplars(observations, pool, 1, "closest")
    with pytest.raises(GptDriverError, match="at least 1"):
        select_exemplars(observations, pool, 0)


def test_in_context_prompts_hold_the_k_exemplars_as_earlier_turns():
    pool, queries = pool_and_queries(n_pool=12, n_queries=3)
    encoder = PromptEncoder()
    chosen = select_exemplars([q.observation for q in queries], pool, 3)
    pairs = exemplar_pairs(pool, encoder, reasoning=True)
    backend = FixedAnswerBackend()
    planner = InContextPlanner(
        LanguageModelPlanner(backend, encoder),
        {q.token: tuple(pairs[i] for i in row) for q, row in zip(queries, chosen)},
    )
    plans = planner.plan([q.observation for q in queries])
    assert [p.token for p in plans] == [q.token for q in queries] and all(p.valid for p in plans)
    assert len(backend.prompts) == 3
    for prompt, query, row in zip(backend.prompts, queries, chosen):
        messages = prompt.messages()
        assert [m["role"] for m in messages] == ["system"] + ["user", "assistant"] * 3 + ["user"]
        assert messages[-1]["content"] == encoder.user_message(query.observation)
        for j, index in enumerate(row):
            example = build_chat(pool[index], encoder)
            assert messages[1 + 2 * j]["content"] == example.user
            assert messages[2 + 2 * j]["content"] == example.assistant
    assert planner.planner.backend is backend  # the exemplar wrapper is only there while planning


def test_frames_with_the_same_prompt_text_keep_their_own_exemplars():
    twins = [make_frame(token="a", scene_id="s1", speed=5.0), make_frame(token="b", scene_id="s2", speed=5.0)]
    backend = FixedAnswerBackend()
    exemplars = {"a": (("user A", "answer A"),), "b": (("user B", "answer B"),)}
    InContextPlanner(LanguageModelPlanner(backend), exemplars).plan([f.observation for f in twins])
    assert [p.exemplars for p in backend.prompts] == [exemplars["a"], exemplars["b"]]
    with pytest.raises(GptDriverError, match="no exemplars"):
        InContextPlanner(LanguageModelPlanner(backend), {}).plan([twins[0].observation])
