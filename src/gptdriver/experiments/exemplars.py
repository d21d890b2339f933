"""Choosing in-context exemplars from the train split, and putting them into prompts.

``nearest`` follows Agent-Driver's memory: each observation's ego status (past positions, velocity,
acceleration, yaw rate, CAN data, mission command: :func:`gptdriver.planners.features.ego_features`)
is standardised by the pool's mean and spread, and the k pool frames nearest in Euclidean distance
are the exemplars, nearest first (ties by pool order). They are found through the experience
memory's exact index (:class:`gptdriver.planners.memory.NearestKeys`) with unit weights.
``random`` draws k distinct pool frames with
a generator seeded by the run seed and the frame's token, so a frame gets the same exemplars
however the run is batched or resumed.

Pool frames of the query's own scene are never chosen: they would show the model the answer.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Frame, Observation
from gptdriver.language.chat import ChatPrompt, Completion, build_chat
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.base import Planner
from gptdriver.planners.features import ego_features
from gptdriver.planners.memory import NearestKeys, key_scale

SELECTIONS = ("nearest", "random")


def select_exemplars(
    queries: Sequence[Observation], pool: Sequence[Frame], k: int, selection: str = "nearest", seed: int = 0
) -> np.ndarray:
    """(N, k) indices into ``pool``: the exemplars of each query, best first (see the module docstring)."""
    if selection not in SELECTIONS:
        raise GptDriverError(f"unknown exemplar selection {selection!r}; choose {' or '.join(SELECTIONS)}")
    if k < 1:
        raise GptDriverError(f"k must be at least 1 exemplar, got {k}")
    if not queries:
        return np.zeros((0, k), dtype=np.int64)
    scene_codes = {
        scene: code for code, scene in enumerate(sorted({f.scene_id for f in pool} | {q.scene_id for q in queries}))
    }
    pool_scenes = np.array([scene_codes[f.scene_id] for f in pool], dtype=np.int64)
    query_scenes = np.array([scene_codes[q.scene_id] for q in queries], dtype=np.int64)
    allowed_counts = len(pool) - np.bincount(pool_scenes, minlength=len(scene_codes))[query_scenes]
    if allowed_counts.min() < k:
        worst = queries[int(np.argmin(allowed_counts))]
        raise GptDriverError(
            f"only {allowed_counts.min()} train frames outside the scene of frame {worst.token!r} can be exemplars, "
            f"fewer than k={k}; lower --k or use a dataset with more train scenes"
        )
    if selection == "random":
        return np.stack(
            [_random_choice(q.token, np.flatnonzero(pool_scenes != s), k, seed) for q, s in zip(queries, query_scenes)]
        )

    pool_features = ego_features([f.observation for f in pool]).astype(np.float64)
    mean, spread = key_scale(pool_features)
    index = NearestKeys((pool_features - mean) / spread, pool_scenes)
    chosen, _ = index.search((ego_features(queries).astype(np.float64) - mean) / spread, query_scenes, k)
    return chosen


def _random_choice(token: str, allowed: np.ndarray, k: int, seed: int) -> np.ndarray:
    token_key = int.from_bytes(hashlib.sha256(token.encode()).digest()[:8], "big")
    return allowed[np.random.default_rng([seed, token_key]).choice(len(allowed), size=k, replace=False)]


def exemplar_pairs(pool: Sequence[Frame], encoder: PromptEncoder, reasoning: bool) -> list[tuple[str, str]]:
    """The solved (user, assistant) pair of each pool frame, as the fine-tuning data has them."""
    return [
        (example.user, example.assistant) for example in (build_chat(f, encoder, reasoning=reasoning) for f in pool)
    ]


class _ExemplarBackend:
    """Puts each prompt's exemplars in front of it (matched by the user message) and asks the backend."""

    def __init__(self, inner, exemplars_by_user: Mapping[str, tuple[tuple[str, str], ...]]):
        self.inner = inner
        self.name = inner.name
        self.exemplars_by_user = exemplars_by_user

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        prompts = [replace(p, exemplars=self.exemplars_by_user[p.user]) for p in prompts]
        return self.inner.complete(prompts, reasoning=reasoning)


class InContextPlanner(Planner):
    """A language-model planner whose every prompt carries solved exemplars as earlier chat turns.

    planner: a :class:`~gptdriver.planners.lm.planner.LanguageModelPlanner` (its backend, prompt
        encoder, reasoning and parser are used as they are).
    exemplars: frame token -> its (user, assistant) exemplar pairs, in prompt order.
    """

    name = "in-context"

    def __init__(self, planner, exemplars: Mapping[str, tuple[tuple[str, str], ...]]):
        self.planner = planner
        self.exemplars = exemplars

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        missing = [o.token for o in observations if o.token not in self.exemplars]
        if missing:
            raise GptDriverError(f"no exemplars were chosen for frames {missing[:3]}")
        users = [self.planner.encoder.user_message(o) for o in observations]
        if len(set(users)) < len(users):
            # Two frames with the same prompt text may have different exemplars: plan them apart.
            return [plan for o in observations for plan in self.plan([o])]
        inner = self.planner.backend
        self.planner.backend = _ExemplarBackend(
            inner, {u: self.exemplars[o.token] for u, o in zip(users, observations)}
        )
        try:
            return self.planner.plan(observations)
        finally:
            self.planner.backend = inner
