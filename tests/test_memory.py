"""The experience memory and the memory baseline: nearest by the weighted key, never the own
scene, exact whatever faiss's float32 rounding, saved and loaded safely, and one-line errors."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import FUTURE_STEPS, Frame
from gptdriver.language.meta_action import meta_action
from gptdriver.planners.features import EGO_FEATURE_GROUPS, EGO_FEATURES, ego_features
from gptdriver.planners.memory import NO_SCENE, ExperienceMemory, KeyWeights, MemoryPlanner, NearestKeys
from gptdriver.planners.registry import fit_baseline, load_planner
from gptdriver.testing import make_frame


def random_frames(n, scenes, seed=0, prefix="p"):
    rng = np.random.default_rng(seed)
    return [
        make_frame(
            token=f"{prefix}{i}",
            scene_id=f"{prefix}-scene-{i % scenes}",
            speed=float(rng.uniform(0, 15)),
            acceleration=float(rng.uniform(-2, 2)),
            command=str(rng.choice(["LEFT", "RIGHT", "FORWARD"])),
            future=np.column_stack([rng.normal(0, 1, FUTURE_STEPS), np.cumsum(rng.uniform(0, 8, FUTURE_STEPS))]),
        )
        for i in range(n)
    ]


def reference_nearest(pool, queries, k, weights=KeyWeights()):
    """Brute force, written out: standardise by the pool, weight, Euclidean, own scene excluded, ties by order."""
    pool_x = ego_features([f.observation for f in pool]).astype(np.float64)
    query_x = ego_features([q.observation for q in queries]).astype(np.float64)
    mean, spread = pool_x.mean(0), pool_x.std(0)
    spread[spread < 1e-12] = 1.0
    scale = np.concatenate([np.full(n, getattr(weights, g)) for g, n in EGO_FEATURE_GROUPS.items()])
    pool_x, query_x = (pool_x - mean) / spread * scale, (query_x - mean) / spread * scale
    chosen = []
    for query, row in zip(queries, query_x):
        distances = np.linalg.norm(pool_x - row, axis=1)
        allowed = [j for j, f in enumerate(pool) if f.scene_id != query.scene_id]
        chosen.append(sorted(allowed, key=lambda j: (distances[j], j))[:k])
    return np.array(chosen)


# -- retrieval --------------------------------------------------------------------------------


def test_retrieval_returns_the_nearest_by_the_standardised_key_in_order():
    pool, queries = random_frames(60, 15), random_frames(12, 12, seed=1, prefix="q")
    memory = ExperienceMemory.build(pool)
    recall = memory.retrieve([q.observation for q in queries], 5)
    np.testing.assert_array_equal(recall.indices, reference_nearest(pool, queries, 5))
    assert np.all(np.diff(recall.distances, axis=1) >= 0)
    np.testing.assert_allclose(memory.futures[recall.indices[0, 0]], pool[recall.indices[0, 0]].truth.future)
    assert memory.meta_actions[recall.indices[0, 0]] == meta_action(pool[recall.indices[0, 0]])


def test_weights_decide_which_group_counts():
    # The query turns left at 10 m/s. One experience drives at its speed but goes straight, the other
    # turns left at 12 m/s: by default the command's one-hot columns outweigh 2 m/s, without them the speed wins.
    fillers = [make_frame(token=f"f{i}", scene_id=f"f{i}", speed=20.0 + i, command="RIGHT") for i in range(20)]
    same_speed = make_frame(token="same-speed", scene_id="a", speed=10.0, command="FORWARD")
    same_command = make_frame(token="same-command", scene_id="b", speed=12.0, command="LEFT")
    query = make_frame(token="q", scene_id="val", speed=10.0, command="LEFT")
    pool = [*fillers, same_speed, same_command]
    cases = (
        (KeyWeights(), "same-command"),
        (KeyWeights(command=0.0), "same-speed"),
        (KeyWeights(velocity=0.0, history=0.0), "same-command"),
    )
    for weights, expected in cases:
        memory = ExperienceMemory.build(pool, weights)
        recall = memory.retrieve([query.observation], 4)
        assert memory.tokens[recall.indices[0, 0]] == expected, weights
        np.testing.assert_array_equal(recall.indices, reference_nearest(pool, [query], 4, weights))


def test_a_frame_never_retrieves_from_its_own_scene():
    pool = random_frames(40, 8)
    memory = ExperienceMemory.build(pool)
    # Train frames asking the memory they are in: their own copy (distance 0) is never the answer.
    recall = memory.retrieve([f.observation for f in pool], 3)
    for frame, row in zip(pool, recall.indices):
        assert all(memory.scene_ids[j] != frame.scene_id for j in row)
    np.testing.assert_array_equal(recall.indices, reference_nearest(pool, pool, 3))
    np.testing.assert_array_equal(
        memory.allowed([pool[0].observation, make_frame(scene_id="new").observation]), [35, 40]
    )


def test_frames_without_a_complete_future_are_not_remembered():
    logged = make_frame(token="gap")
    incomplete = Frame.build(logged.observation, replace(logged.truth, future_mask=np.arange(FUTURE_STEPS) < 4))
    memory = ExperienceMemory.build([make_frame(token="a", scene_id="s"), incomplete])
    assert memory.tokens == ("a",)
    with pytest.raises(GptDriverError, match="none of the 1 training frames has a complete human future"):
        ExperienceMemory.build([incomplete])


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_the_index_is_exact_with_ties_and_beyond_float32(offset):
    # 3000 keys, every tenth a copy of the one before (ties), in 60 scenes. With an offset of 1e4
    # float32 cannot tell the keys apart, and the exact fallback must answer.
    rng = np.random.default_rng(4)
    keys = rng.normal(0, 1, (3000, 6))
    keys[1::10] = keys[0::10]
    keys += offset
    scenes = np.arange(3000) // 50
    queries = np.concatenate([keys[::97] + rng.normal(0, 1e-3, (31, 6)), keys[:5]])
    query_scenes = np.concatenate([scenes[::97], np.full(5, NO_SCENE)])
    index = NearestKeys(keys, scenes)
    chosen, distances = index.search(queries, query_scenes, 7)
    for row, (query, scene) in enumerate(zip(queries, query_scenes)):
        exact = np.linalg.norm(keys - query, axis=1)
        allowed = np.flatnonzero(scenes != scene)
        expected = allowed[np.lexsort((allowed, exact[allowed]))][:7]
        np.testing.assert_array_equal(chosen[row], expected)
        np.testing.assert_allclose(distances[row], exact[expected], rtol=1e-9, atol=1e-9)
    assert chosen[-5, 0] == 0 and chosen[-4, :2].tolist() == [0, 1]  # a tie goes to the earlier row


def test_retrieval_errors():
    memory = ExperienceMemory.build(random_frames(6, 3))
    with pytest.raises(GptDriverError, match="fewer than k=5"):
        memory.retrieve([random_frames(1, 1)[0].observation], 5)  # 4 outside the query's scene p-scene-0
    with pytest.raises(GptDriverError, match="at least 1"):
        memory.retrieve([random_frames(1, 1)[0].observation], 0)
    assert memory.retrieve([], 3).indices.shape == (0, 3)


# -- the memory baseline ----------------------------------------------------------------------


def test_memory_baseline_plans_the_nearest_future_or_the_mean_of_k():
    pool, queries = random_frames(30, 10), random_frames(4, 4, seed=2, prefix="q")
    observations = [q.observation for q in queries]
    nearest = reference_nearest(pool, queries, 3)
    top1 = fit_baseline("memory", pool).plan(observations)
    mean3 = fit_baseline("memory", pool, settings={"k": 3}).plan(observations)
    for plan_1, plan_3, row, query in zip(top1, mean3, nearest, queries):
        assert plan_1.token == plan_3.token == query.token
        np.testing.assert_allclose(plan_1.trajectory, pool[row[0]].truth.future)
        assert plan_1.meta_action == meta_action(pool[row[0]])
        np.testing.assert_allclose(plan_3.trajectory, np.mean([pool[j].truth.future for j in row], axis=0))
        actions = [meta_action(pool[j]) for j in row]
        assert plan_3.meta_action in actions and actions.count(plan_3.meta_action) == max(map(actions.count, actions))


def test_memory_baseline_fails_frames_that_lack_k_experiences_outside_their_scene():
    pool = [make_frame(token=f"a{i}", scene_id="big", speed=5.0 + i) for i in range(4)] + [
        make_frame(token="b", scene_id="small")
    ]
    planner = MemoryPlanner(k=2).fit(pool)
    inside, outside = planner.plan([pool[0].observation, make_frame(token="val", scene_id="val").observation])
    assert inside.trajectory is None and inside.failure == "only 1 experiences outside scene 'big', fewer than k=2"
    assert outside.valid


def test_memory_baseline_bad_settings_and_untrained_use_are_one_line_errors():
    cases = (
        ({"k": 0}, "k: Input should be greater than or equal to 1"),
        ({"weights": {"speed": 1}}, "weights.speed"),
        ({"weights": {"command": -1}}, "weights.command"),
    )
    for settings, message in cases:
        with pytest.raises(GptDriverError, match=message) as error:
            MemoryPlanner(**settings)
        assert "\n" not in str(error.value)
    with pytest.raises(GptDriverError, match="memory has no experiences: call fit"):
        MemoryPlanner().plan([make_frame().observation])
    with pytest.raises(GptDriverError, match="training split is empty"):
        fit_baseline("memory", [])


def test_saved_memory_loads_and_plans_the_same(tmp_path):
    pool, queries = random_frames(30, 10), random_frames(5, 5, seed=2, prefix="q")
    observations = [q.observation for q in queries]
    planner = MemoryPlanner(k=2, weights={"command": 2.0}).fit(pool)
    planner.save_pretrained(tmp_path / "memory")
    assert sorted(p.name for p in (tmp_path / "memory").iterdir()) == [
        "config.json",
        "memory.json",
        "memory.safetensors",
    ]
    loaded = load_planner(tmp_path / "memory")
    assert isinstance(loaded, MemoryPlanner) and loaded.config == planner.config
    assert loaded.memory.tokens == planner.memory.tokens and loaded.memory.scene_ids == planner.memory.scene_ids
    for before, after in zip(planner.plan(observations), loaded.plan(observations)):
        np.testing.assert_array_equal(before.trajectory, after.trajectory)
        assert before.meta_action == after.meta_action


def _edit_json(path, **changes):
    content = json.loads(path.read_text())
    content.update(changes)
    path.write_text(json.dumps(content))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "memory.json").unlink(), "no memory.json; no experience memory was saved here"),
        (lambda d: (d / "memory.json").write_text("{oops"), "memory.json: unreadable memory index: not valid JSON"),
        (lambda d: _edit_json(d / "memory.json", format_version=7), "format version 7"),
        (
            lambda d: _edit_json(d / "memory.json", tokens=["a", "b"]),
            f"array 'keys' is \\(30, {EGO_FEATURES}\\), expected \\(2, {EGO_FEATURES}\\)",
        ),
        (lambda d: _edit_json(d / "memory.json", scenes=["only-one"]), "array 'scene' points past the 1 names"),
        (lambda d: _edit_json(d / "memory.json", weights={"command": -1}), "key weights: bad settings"),
        (
            lambda d: _edit_json(d / "memory.json", weights={"command": 3.0}),
            "key weights of config.json and memory.json differ",
        ),
        (
            lambda d: (d / "memory.safetensors").write_bytes(b"junk"),
            "memory.safetensors: unreadable or corrupt safetensors",
        ),
        (lambda d: (d / "memory.safetensors").unlink(), "no memory.safetensors"),
        (lambda d: _edit_json(d / "config.json", config={"k": "many"}), "config.json: memory: bad settings \\(k:"),
    ],
)
def test_a_damaged_memory_directory_is_a_one_line_error(tmp_path, damage, message):
    directory = tmp_path / "memory"
    MemoryPlanner(weights={"command": 2.0}).fit(random_frames(30, 10)).save_pretrained(directory)
    damage(directory)
    with pytest.raises(GptDriverError, match=message) as error:
        load_planner(directory)
    assert "\n" not in str(error.value)


def test_queries_split_into_chunks_answer_as_one_batch(monkeypatch):
    import gptdriver.planners.memory as memory_module

    rng = np.random.default_rng(5)
    keys, scenes = rng.normal(0, 1, (800, 5)), np.repeat(np.arange(8), 100)
    queries, query_scenes = rng.normal(0, 1, (40, 5)), rng.integers(-1, 8, 40)
    whole = NearestKeys(keys, scenes).search(queries, query_scenes, 4)
    monkeypatch.setattr(memory_module, "_CANDIDATES_PER_CHUNK", 300)  # 1 or 2 queries per faiss call
    chunked = NearestKeys(keys, scenes).search(queries, query_scenes, 4)
    np.testing.assert_array_equal(chunked[0], whole[0])
    np.testing.assert_array_equal(chunked[1], whole[1])
