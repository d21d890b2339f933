"""Experience memory: the past driving most like the present moment, after Agent-Driver's memory.

Each experience is one training frame whose human future is complete:

* key: its ego status (:func:`~gptdriver.planners.features.ego_features`: past positions,
  velocity, acceleration, yaw rate, CAN data, mission command), standardised by the memory's
  per-column mean and spread, each column then multiplied by its group's weight
  (:class:`KeyWeights`; all 1 by default, 0 ignores a group);
* value: the human future, (6, 2) in the ego frame (x right, y forward, metres) at 0.5 .. 3 s,
  and its meta action (e.g. ``MOVE FORWARD WITH A CONSTANT SPEED``).

A query retrieves the k experiences whose keys are nearest in Euclidean distance, nearest first,
ties by memory order. Experiences of the query's own scene are never retrieved: a train frame
then sees what a val frame sees, neighbours of a few tenths of a second apart being near copies
of the answer.

The index is faiss's exact flat L2 index (:class:`NearestKeys`; why that one, and its build and
query times at 30k and 300k entries: ``docs/memory.md``). A memory saves as two files beside a
planner's ``config.json``: ``memory.safetensors`` (the raw keys, futures and code arrays) and
``memory.json`` (scene ids, frame tokens, meta-action texts and the key weights), so loading runs
no pickled code.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gptdriver import __version__, safejson
from gptdriver.errors import GptDriverError, invalid_settings
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_STEPS, Frame, Observation
from gptdriver.io import atomic_output, write_json_atomically
from gptdriver.language.meta_action import meta_action
from gptdriver.planners.base import Planner
from gptdriver.planners.features import EGO_FEATURE_GROUPS, EGO_FEATURES, ego_features
from gptdriver.planners.registry import CONFIG_FILE, saved_settings, write_saved_config

MEMORY_ARRAYS_FILE = "memory.safetensors"
MEMORY_INDEX_FILE = "memory.json"
MEMORY_FORMAT_VERSION = 1
NO_SCENE = -1  # scene code of a query whose scene has no experience in the memory

# Queries re-ranked at a time: at most 512, and at most 2^18 candidates in all (the (queries,
# candidates, features) float64 differences stay under about 40 MB).
_QUERY_CHUNK = 512
_CANDIDATES_PER_CHUNK = 2**18
# Fewer queries than this search on one OpenMP thread: waking faiss's threads for a single query
# cost far more than the search itself on a busy machine (docs/memory.md).
_ONE_THREAD_QUERIES = 64
# faiss ranks in float32. Its squared distances are trusted to within this share of
# |query|^2 + max |key|^2 (float32 carries ~6e-8; the sums over ~20 columns stay well inside).
_FLOAT32_TOLERANCE = 1e-5


class KeyWeights(BaseModel):
    """Weight of each ego-status group in the key, applied to its standardised columns."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    history: float = Field(1.0, ge=0, description="past positions, t-2 s .. t-0.5 s")
    velocity: float = Field(1.0, ge=0)
    acceleration: float = Field(1.0, ge=0)
    yaw_rate: float = Field(1.0, ge=0)
    can_speed: float = Field(1.0, ge=0, description="CAN speed and its presence flag")
    steering: float = Field(1.0, ge=0, description="steering curvature and its presence flag")
    command: float = Field(1.0, ge=0, description="the one-hot mission command")

    def columns(self) -> np.ndarray:
        """(EGO_FEATURES,) float64 multiplier of each ego-feature column."""
        return np.concatenate([np.full(width, getattr(self, group)) for group, width in EGO_FEATURE_GROUPS.items()])


def key_scale(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column (mean, spread) of (N, D) keys; constant columns keep spread 1 (they cannot tell
    frames apart)."""
    spread = keys.std(axis=0)
    return keys.mean(axis=0), np.where(spread > 1e-12, spread, 1.0)


class NearestKeys:
    """Exact k nearest rows of a key matrix by Euclidean distance, never from the query's scene.

    keys: (N, D) float64, already scaled; scenes: (N,) int64 scene code of each row.

    faiss's flat index ranks in float32 a few more candidates than a query needs (k, plus the rows
    of its own scene, plus a margin); they are re-ranked with float64 distances, ties by row. Where
    the k-th distance comes within float32 error of the last candidate's, a row left out could
    belong in the k: that query is answered by an exact float64 scan instead. So the answer is the
    exact float64 one, whatever faiss's rounding and order.
    """

    def __init__(self, keys: np.ndarray, scenes: np.ndarray):
        import faiss

        self.keys = np.ascontiguousarray(keys, dtype=np.float64)
        self.scenes = np.asarray(scenes, dtype=np.int64)
        if self.keys.ndim != 2 or len(self.scenes) != len(self.keys):
            raise ValueError(
                f"keys must be (N, D) with one scene per row; got {self.keys.shape} and {self.scenes.shape}"
            )
        self.scene_sizes = np.bincount(self.scenes, minlength=1) if len(self.scenes) else np.zeros(1, dtype=np.int64)
        self.max_norm = float(np.einsum("nd,nd->n", self.keys, self.keys).max(initial=0.0))
        self.index = faiss.IndexFlatL2(self.keys.shape[1])
        self.index.add(self.keys.astype(np.float32))

    def __len__(self) -> int:
        return len(self.keys)

    def allowed(self, query_scenes: np.ndarray) -> np.ndarray:
        """(M,) how many rows each query may retrieve: those outside its scene."""
        return len(self.keys) - self._own_sizes(query_scenes)

    def search(self, queries: np.ndarray, query_scenes: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest rows of each query outside its scene, nearest first.

        queries: (M, D) scaled like the keys; query_scenes: (M,) codes, NO_SCENE for a scene with no
        rows. Returns (M, k) int64 row indices and (M, k) float64 Euclidean distances.
        """
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        query_scenes = np.asarray(query_scenes, dtype=np.int64)
        if k < 1:
            raise GptDriverError(f"k must be at least 1 experience, got {k}")
        own = self._own_sizes(query_scenes)
        if len(queries) and (len(self.keys) - own).min() < k:
            raise GptDriverError(
                f"only {(len(self.keys) - own).min()} memory entries lie outside a query's scene, fewer than k={k}"
            )
        indices = np.empty((len(queries), k), dtype=np.int64)
        squared = np.empty((len(queries), k), dtype=np.float64)
        # Each query asks for k + its scene's rows + a margin, rounded up to a power of two so a
        # few calls serve every query.
        fetch = np.minimum(len(self.keys), 2 ** np.ceil(np.log2(2 * k + 8 + own)).astype(np.int64))
        for size in np.unique(fetch):
            group = np.flatnonzero(fetch == size)
            chunk = max(1, min(_QUERY_CHUNK, _CANDIDATES_PER_CHUNK // int(size)))
            for start in range(0, len(group), chunk):
                rows = group[start : start + chunk]
                indices[rows], squared[rows] = self._search_rows(queries[rows], query_scenes[rows], k, int(size))
        return indices, np.sqrt(squared)

    def _own_sizes(self, query_scenes: np.ndarray) -> np.ndarray:
        known = (query_scenes >= 0) & (query_scenes < len(self.scene_sizes))
        return np.where(known, self.scene_sizes[np.where(known, query_scenes, 0)], 0)

    def _search_rows(
        self, queries: np.ndarray, scenes: np.ndarray, k: int, fetch: int
    ) -> tuple[np.ndarray, np.ndarray]:
        with _faiss_threads(1 if len(queries) < _ONE_THREAD_QUERIES else None):
            index_squared, candidates = self.index.search(queries.astype(np.float32), fetch)  # (m, fetch), ascending
        exact = np.einsum("mfd,mfd->mf", *(2 * [self.keys[candidates] - queries[:, None, :]]))
        exact[self.scenes[candidates] == scenes[:, None]] = np.inf
        chosen, chosen_squared = _first_k(exact, candidates, k)
        tolerance = _FLOAT32_TOLERANCE * (np.einsum("md,md->m", queries, queries) + self.max_norm)
        unsure = (fetch < len(self.keys)) & ~(chosen_squared[:, -1] < index_squared[:, -1] - 2 * tolerance)
        for row in np.flatnonzero(unsure):
            # Every row left out is at least the last candidate's distance minus the tolerance; here
            # that does not rule it out, so scan them all. Every row tied with the k-th stays in.
            distances = np.einsum("nd,nd->n", *(2 * [self.keys - queries[row]]))
            distances[self.scenes == scenes[row]] = np.inf
            near = np.flatnonzero(distances <= np.partition(distances, k - 1)[k - 1])
            row_chosen, row_squared = _first_k(distances[near][None], near[None], k)
            chosen[row], chosen_squared[row] = row_chosen[0], row_squared[0]
        return chosen, chosen_squared


@contextmanager
def _faiss_threads(threads: int | None) -> Iterator[None]:
    """faiss's OpenMP threads set to ``threads`` inside (None: as they are), restored after."""
    import faiss

    before = faiss.omp_get_max_threads()
    if threads is not None:
        faiss.omp_set_num_threads(threads)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _first_k(distances: np.ndarray, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the ids of the k smallest distances, ties by id, and those distances; (m, k) each."""
    order = np.lexsort((ids, distances), axis=1)[:, :k]
    return np.take_along_axis(ids, order, axis=1), np.take_along_axis(distances, order, axis=1)


@dataclass(frozen=True)
class Recall:
    """What a memory retrieved for M queries, nearest first.

    indices: (M, k) int64 experience indices; distances: (M, k) float64 weighted standardised
    key distances.
    """

    indices: np.ndarray
    distances: np.ndarray


class ExperienceMemory:
    """Experiences from training frames, retrievable by ego status (see the module docstring).

    keys: (N, EGO_FEATURES) float64 raw ego features; futures: (N, 6, 2) float64 human futures,
    ego frame, metres; meta_actions, tokens, scene_ids: one per experience.
    """

    def __init__(
        self,
        keys: np.ndarray,
        futures: np.ndarray,
        meta_actions: Sequence[str],
        tokens: Sequence[str],
        scene_ids: Sequence[str],
        weights: KeyWeights | None = None,
    ):
        self.keys = np.asarray(keys, dtype=np.float64)
        self.futures = np.asarray(futures, dtype=np.float64)
        self.meta_actions = tuple(meta_actions)
        self.tokens = tuple(tokens)
        self.scene_ids = tuple(scene_ids)
        self.weights = weights or KeyWeights()
        n = len(self.tokens)
        if n == 0:
            raise GptDriverError("an experience memory needs at least one frame with a complete human future")
        if self.keys.shape != (n, EGO_FEATURES) or self.futures.shape != (n, FUTURE_STEPS, 2):
            raise ValueError(f"keys {self.keys.shape} and futures {self.futures.shape} do not hold {n} experiences")
        if not n == len(self.meta_actions) == len(self.scene_ids):
            raise ValueError("every experience needs one meta action, token and scene id")
        self.mean, self.spread = key_scale(self.keys)
        self.column_weights = self.weights.columns()
        self.scene_codes = {scene: code for code, scene in enumerate(dict.fromkeys(self.scene_ids))}
        self.index = NearestKeys(self.scaled(self.keys), np.array([self.scene_codes[s] for s in self.scene_ids]))

    @classmethod
    def build(cls, frames: Sequence[Frame], weights: KeyWeights | None = None) -> ExperienceMemory:
        """A memory of every frame with a complete human future (the others have no meta action)."""
        complete = [f for f in frames if f.truth.future_mask.all()]
        if not complete:
            raise GptDriverError(f"none of the {len(frames)} training frames has a complete human future to remember")
        return cls(
            ego_features([f.observation for f in complete]),
            np.array([f.truth.future for f in complete]),
            [meta_action(f) for f in complete],
            [f.token for f in complete],
            [f.scene_id for f in complete],
            weights,
        )

    def __len__(self) -> int:
        return len(self.keys)

    def scaled(self, keys: np.ndarray) -> np.ndarray:
        """(M, EGO_FEATURES) raw ego features as index keys: standardised, then weighted."""
        return (np.asarray(keys, dtype=np.float64) - self.mean) / self.spread * self.column_weights

    def query_scenes(self, observations: Sequence[Observation]) -> np.ndarray:
        """(M,) scene code of each observation, NO_SCENE where the memory has none of its scene."""
        return np.array([self.scene_codes.get(o.scene_id, NO_SCENE) for o in observations], dtype=np.int64)

    def allowed(self, observations: Sequence[Observation]) -> np.ndarray:
        """(M,) how many experiences each observation may retrieve (those outside its scene)."""
        return self.index.allowed(self.query_scenes(observations))

    def retrieve(self, observations: Sequence[Observation], k: int) -> Recall:
        """The k experiences nearest each observation, outside its scene, nearest first."""
        if not observations:
            return Recall(np.zeros((0, k), dtype=np.int64), np.zeros((0, k)))
        indices, distances = self.index.search(
            self.scaled(ego_features(observations)), self.query_scenes(observations), k
        )
        return Recall(indices, distances)

    def experiences(self, observation: Observation, k: int) -> list[tuple[np.ndarray, str]]:
        """The k experiences nearest one observation as (future (6, 2), meta action) pairs, nearest
        first: what the prompt's memory section reads (:class:`~gptdriver.language.prompts.PromptEncoder`)."""
        return [(self.futures[j], self.meta_actions[j]) for j in self.retrieve([observation], k).indices[0]]

    # -- saving and loading ------------------------------------------------------------------

    def save(self, directory: str | Path) -> None:
        """Write ``memory.safetensors`` and ``memory.json`` into ``directory`` (which must exist)."""
        from safetensors.numpy import save_file

        directory = Path(directory)
        scenes = list(self.scene_codes)
        actions = sorted(set(self.meta_actions))
        arrays = {
            "keys": self.keys,
            "futures": self.futures,
            "scene": np.array([self.scene_codes[s] for s in self.scene_ids], dtype=np.int64),
            "meta_action": np.array([actions.index(a) for a in self.meta_actions], dtype=np.int64),
        }
        index = {
            "format_version": MEMORY_FORMAT_VERSION,
            "experiences": len(self),
            "weights": self.weights.model_dump(),
            "scenes": scenes,
            "meta_actions": actions,
            "tokens": list(self.tokens),
        }
        try:
            with atomic_output(directory / MEMORY_ARRAYS_FILE) as partial:
                save_file(arrays, str(partial))
            write_json_atomically(directory / MEMORY_INDEX_FILE, index, indent=None)
        except OSError as exc:
            raise GptDriverError(f"cannot save the experience memory to {directory}: {exc.strerror or exc}") from None

    @classmethod
    def load(cls, directory: str | Path) -> ExperienceMemory:
        """A memory saved with :meth:`save`; a missing or corrupt file is a one-line GptDriverError."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        directory = Path(directory)
        index_path, arrays_path = directory / MEMORY_INDEX_FILE, directory / MEMORY_ARRAYS_FILE
        if not index_path.exists():
            raise GptDriverError(f"{directory}: no {MEMORY_INDEX_FILE}; no experience memory was saved here")
        index = safejson.read(index_path, "memory index")
        if not isinstance(index, dict) or index.get("format_version") != MEMORY_FORMAT_VERSION:
            version = index.get("format_version") if isinstance(index, dict) else None
            raise GptDriverError(
                f"{index_path}: format version {version!r}, this gptdriver reads {MEMORY_FORMAT_VERSION}"
            )
        try:
            arrays = load_file(arrays_path)
        except FileNotFoundError:
            raise GptDriverError(f"{directory}: no {MEMORY_ARRAYS_FILE}") from None
        except (SafetensorError, OSError, ValueError) as exc:
            raise GptDriverError(f"{arrays_path}: unreadable or corrupt safetensors ({exc})") from None
        weights = index.get("weights", {})
        if not isinstance(weights, dict):
            raise GptDriverError(f"{index_path}: 'weights' must be an object of group weights")
        try:
            weights = KeyWeights(**weights)
        except ValidationError as exc:
            raise invalid_settings(f"{index_path}: key weights", exc) from None
        scenes, actions, tokens = index.get("scenes"), index.get("meta_actions"), index.get("tokens")
        if not all(isinstance(v, list) and all(isinstance(s, str) for s in v) for v in (scenes, actions, tokens)):
            raise GptDriverError(f"{index_path}: 'scenes', 'meta_actions' and 'tokens' must be lists of strings")
        n = len(tokens)
        expected = {"keys": (n, EGO_FEATURES), "futures": (n, FUTURE_STEPS, 2), "scene": (n,), "meta_action": (n,)}
        for name, shape in expected.items():
            if name not in arrays or arrays[name].shape != shape:
                got = arrays[name].shape if name in arrays else "missing"
                raise GptDriverError(
                    f"{arrays_path}: array {name!r} is {got}, expected {shape} for {n} experiences with "
                    f"{EGO_FEATURES} ego features; rebuild the memory"
                )
        for name, vocabulary in (("scene", scenes), ("meta_action", actions)):
            codes = arrays[name]
            if n and (codes.min() < 0 or codes.max() >= len(vocabulary)):
                raise GptDriverError(
                    f"{arrays_path}: array {name!r} points past the {len(vocabulary)} names in {index_path}"
                )
        if not (np.isfinite(arrays["keys"]).all() and np.isfinite(arrays["futures"]).all()):
            raise GptDriverError(f"{arrays_path}: keys or futures hold NaN or infinity")
        return cls(
            arrays["keys"],
            arrays["futures"],
            [actions[i] for i in arrays["meta_action"]],
            tokens,
            [scenes[i] for i in arrays["scene"]],
            weights,
        )


# -- the memory as a planner ---------------------------------------------------------------------


class MemoryConfig(BaseModel):
    """Settings of the memory baseline (saved in ``config.json``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    k: int = Field(1, ge=1, description="plan with the mean future of the k nearest experiences (1: the nearest alone)")
    weights: KeyWeights = KeyWeights()


class MemoryPlanner(Planner):
    """Plans with what the human drove in the most similar past moments: the future of the nearest
    experience, or the waypoint-wise mean of the k nearest.

    Its meta action is the one most of the k drove (ties to the nearer). A frame with fewer than k
    experiences outside its scene fails with that reason, and evaluation counts it.
    """

    name = "memory"

    def __init__(self, **settings):
        try:
            self.config = MemoryConfig(**settings)
        except ValidationError as exc:
            raise invalid_settings(self.name, exc) from None
        self.memory: ExperienceMemory | None = None

    def fit(self, frames: Sequence[Frame], progress: bool = False) -> MemoryPlanner:
        """Remember the frames (those with a complete human future). ``progress`` is there for the
        baselines' common interface: building is a single pass with nothing to report."""
        self.memory = ExperienceMemory.build(frames, self.config.weights)
        return self

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        memory = self._memory()
        started = time.perf_counter()
        k = self.config.k
        allowed = memory.allowed(observations)
        answerable = [i for i, count in enumerate(allowed) if count >= k]
        recall = memory.retrieve([observations[i] for i in answerable], k)
        futures = memory.futures[recall.indices].mean(axis=1)  # (M, 6, 2)
        actions = [_most_common([memory.meta_actions[j] for j in row]) for row in recall.indices]
        latency = (time.perf_counter() - started) / max(len(observations), 1)
        plans = [
            Plan(
                token=o.token,
                trajectory=None,
                failure=f"only {count} experiences outside scene {o.scene_id!r}, fewer than k={k}",
                latency_s=latency,
            )
            for o, count in zip(observations, allowed)
        ]
        for position, future, action in zip(answerable, futures, actions):
            plans[position] = Plan(
                token=observations[position].token, trajectory=future, meta_action=action, latency_s=latency
            )
        return plans

    def _memory(self) -> ExperienceMemory:
        if self.memory is None:
            raise GptDriverError(
                f"{self.name} has no experiences: call fit(frames) or load it with from_pretrained(dir)"
            )
        return self.memory

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` and the memory's two files into ``directory`` (created if needed)."""
        memory = self._memory()
        directory = Path(directory)
        try:
            directory.mkdir(parents=True, exist_ok=True)
            memory.save(directory)
            saved = {
                "planner": self.name,
                "format_version": MEMORY_FORMAT_VERSION,
                "gptdriver_version": __version__,
                "experiences": len(memory),
                "config": self.config.model_dump(mode="json"),
            }
            write_saved_config(directory, saved)
        except OSError as exc:
            raise GptDriverError(f"cannot save {self.name} to {directory}: {exc.strerror or exc}") from None
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> MemoryPlanner:
        """Load a planner saved with :meth:`save_pretrained`; a bad directory is a GptDriverError."""
        directory = Path(directory)
        saved, settings = saved_settings(directory, cls.name)
        try:
            planner = cls(**settings)
        except GptDriverError as exc:
            raise GptDriverError(f"{directory / CONFIG_FILE}: {exc}") from None
        planner.memory = ExperienceMemory.load(directory)
        if planner.memory.weights != planner.config.weights:
            raise GptDriverError(f"{directory}: the key weights of {CONFIG_FILE} and {MEMORY_INDEX_FILE} differ")
        return planner


def _most_common(actions: Sequence[str]) -> str:
    """The most frequent text, ties to the one that comes first."""
    counts = {action: actions.count(action) for action in dict.fromkeys(actions)}
    return max(counts, key=counts.__getitem__)
