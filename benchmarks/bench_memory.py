"""The experience memory: its index's build and query time at 30k and 300k entries, and the
memory baseline against constant velocity and the ego MLP.

    .venv/bin/python benchmarks/bench_memory.py [--sizes 30000 300000] [--queries 2000] [--keys kinematic|gaussian]
    .venv/bin/python benchmarks/bench_memory.py --data runs/maps/all runs/maps/ngsim [--seed 0] [--resamples 2000]
    .venv/bin/python benchmarks/bench_memory.py --tune runs/maps/all runs/maps/ngsim

The keys are synthetic ego statuses with the layout of ``ego_features``: a speed, acceleration
and yaw rate per entry give the past positions through a constant-turn-rate model (plus 5 cm of
noise), half the entries carry CAN data, and the mission command is drawn at random; entries
come in scenes of 200 (``--keys gaussian``: independent standard normal columns instead, the
worst case for a tree). They are standardised as the memory does. Each size is measured for:

* build: the index over every key (faiss's flat L2 index here; the memory recomputes it on load);
* val queries: entries of no scene in the memory, k = 1 and k = 16;
* train queries: entries of the memory itself, each excluding its own scene's 200 entries;
* one query alone (closed-loop planning asks one frame at a time), median of 50;

against the exact numpy scan that the ICL exemplar selection used before (a (512, N) block of
squared distances at a time, float64), and scikit-learn's KD tree where scikit-learn is installed
(it is not a dependency; ``pip install scikit-learn`` to compare). Times are wall seconds on this
machine, single process.

``--data DIR...`` trains the ego MLP (``--seed``) and builds the memory on each dataset's train
split, then prints UniAD L2 and collision on its val split for constant velocity, the ego MLP,
the memory's nearest experience (k = 1) and the mean of its 16 nearest, overall and by command,
with each planner's difference to constant velocity in average L2 (95 % scene bootstrap; the
helpers of ``bench_maps.py``), and the mean number of user-message tokens the ``--memory K``
prompt section adds on those frames (K = 1 and 3; GPT-3.5's cl100k and the embedded model's
tokenizer).

``--tune DIR...`` chooses k and the key weights on a split carved from train (a fifth of the train
scenes held out, as the MLPs' early stopping does), never on val: it prints the held-out L2 /
collision of a small grid, then scores the best setting and the defaults on val.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gptdriver.planners.memory import NO_SCENE, NearestKeys, key_scale

SCENE_SIZE = 200


def synthetic_keys(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 20) float64 ego-status keys in ``ego_features``' column order."""
    speed, acceleration, yaw_rate = rng.uniform(0, 30, count), rng.normal(0, 1.5, count), rng.normal(0, 0.08, count)
    times = 0.5 * np.arange(-4, 0)  # the four past rows, seconds
    heading = yaw_rate[:, None] * times[None, :]
    travelled = speed[:, None] * times + 0.5 * acceleration[:, None] * times**2
    history = np.stack([travelled * np.sin(heading), travelled * np.cos(heading)], axis=-1).reshape(count, 8)
    history += rng.normal(0, 0.05, history.shape)
    has_can = rng.random(count) < 0.5
    return np.column_stack(
        [
            history,
            np.zeros(count),
            speed,
            rng.normal(0, 0.3, count),
            acceleration,
            yaw_rate,
            np.where(has_can, speed, 0.0),
            has_can,
            np.where(has_can, yaw_rate / np.maximum(speed, 1.0), 0.0),
            has_can,
            np.eye(3)[rng.integers(0, 3, count)],
        ]
    )


def numpy_scan(
    keys: np.ndarray, scenes: np.ndarray, queries: np.ndarray, query_scenes: np.ndarray, k: int
) -> np.ndarray:
    """The exact block scan the exemplar selection used before the index: (M, k) indices."""
    norms = np.einsum("nd,nd->n", keys, keys)
    chosen = np.empty((len(queries), k), dtype=np.int64)
    for start in range(0, len(queries), 512):
        block = queries[start : start + 512]
        distances = np.einsum("md,md->m", block, block)[:, None] + norms[None, :] - 2.0 * block @ keys.T
        distances[query_scenes[start : start + 512, None] == scenes[None, :]] = np.inf
        candidates = np.argpartition(distances, k - 1, axis=1)[:, :k]
        rows = np.arange(len(block))[:, None]
        chosen[start : start + len(block)] = candidates[
            rows, np.lexsort((candidates, distances[rows, candidates]), axis=1)
        ]
    return chosen


def print_row(entries: int, method: str, build: float, batches: tuple[float, ...], one: float, queries: int) -> None:
    """One table row: build seconds, each batch's time in ms per query, the lone query in ms."""
    val_1, val_16, train_16 = (f"{1e3 * seconds / queries:.3f}" for seconds in batches)
    print(f"{entries:>8} {method:<14}{build:>9.3f}{val_1:>14}{val_16:>15}{train_16:>17}{1e3 * one:>14.2f}")


def timed(function, *args) -> tuple[float, object]:
    started = time.perf_counter()
    result = function(*args)
    return time.perf_counter() - started, result


def compare_planners(path: str, seed: int, resamples: int) -> None:
    """The memory baseline against constant velocity and the ego MLP on ``path``'s val split."""
    from bench_maps import compare
    from gptdriver.dataset import load_dataset
    from gptdriver.planners.registry import fit_baseline

    dataset = load_dataset(path)
    train = dataset.split("train")
    val = [f for f in dataset.split("val") if f.truth.future_mask.all()]
    print(f"\n{path}: {len(train)} train frames, {len(val)} val frames in {len({f.scene_id for f in val})} scenes")
    planners = {"constant-velocity": fit_baseline("constant-velocity", [])}
    for label, name, settings in (
        ("ego-mlp", "ego-mlp", {}),
        ("memory k=1", "memory", {"k": 1}),
        ("memory k=16", "memory", {"k": 16}),
    ):
        seconds, planners[label] = timed(
            lambda name=name, settings=settings: fit_baseline(name, train, seed=seed, settings=settings)
        )
        print(f"  {label}: trained or built in {seconds:.2f} s")
    compare(val, planners, "constant-velocity", resamples, seed)
    memory = planners["memory k=1"].memory
    for name, (without, added) in memory_token_cost(val, memory).items():
        print(
            f"  --memory K adds, per frame, to {without:.1f} user tokens ({name}): "
            + ", ".join(f"K={k}: {a:.1f}" for k, a in added.items())
        )


# Key weights tried by --tune: the defaults, then more or less of each group that could matter.
TUNING_WEIGHTS = (
    {},
    {"command": 3.0},
    {"history": 0.5},
    {"velocity": 2.0},
    {"velocity": 3.0, "command": 3.0},
    {"yaw_rate": 3.0},
    {"can_speed": 0.0, "steering": 0.0},
)
TUNING_K = (1, 4, 16, 64)


def tune(path: str, seed: int, resamples: int) -> None:
    """Choose the memory's k and weights on held-out train scenes, then score the choice on val."""
    from bench_maps import compare
    from gptdriver.dataset import load_dataset
    from gptdriver.evaluation.evaluate import evaluate_plans
    from gptdriver.planners.memory import MemoryPlanner
    from gptdriver.planners.mlp import held_out_mask
    from gptdriver.planners.registry import fit_baseline

    dataset = load_dataset(path)
    train = [f for f in dataset.split("train") if f.truth.future_mask.all()]
    held = held_out_mask(train, 0.2, seed)
    remembered, tuning = [f for f, h in zip(train, held) if not h], [f for f, h in zip(train, held) if h]
    print(f"\n{path}: remembering {len(remembered)} train frames, tuning on {len(tuning)} held-out train frames")
    scores = {}
    for weights in TUNING_WEIGHTS:
        cells = []
        for k in TUNING_K:
            planner = MemoryPlanner(k=k, weights=weights).fit(remembered)
            result = evaluate_plans(
                tuning, {p.token: p for p in planner.plan([f.observation for f in tuning])}, convention="uniad"
            )
            scores[(k, tuple(weights.items()))] = result.l2["avg"]
            cells.append(f"k={k} {result.l2['avg']:.3f} / {result.collision['avg']:.2f}")
        print(f"  {str(weights or 'unit weights'):<38}" + "  ".join(cells))
    k, weights = min(scores, key=scores.__getitem__)
    print(f"  best on held-out train: k={k}, weights {dict(weights) or 'unit'}; on val:")
    val = [f for f in dataset.split("val") if f.truth.future_mask.all()]
    planners = {
        "constant-velocity": fit_baseline("constant-velocity", []),
        "memory k=16": fit_baseline("memory", dataset.split("train"), settings={"k": 16}),
        "memory tuned": fit_baseline("memory", dataset.split("train"), settings={"k": k, "weights": dict(weights)}),
    }
    compare(val, planners, "constant-velocity", resamples, seed)


def memory_token_cost(frames, memory) -> dict[str, tuple[float, dict[int, float]]]:
    """Per tokenizer: the mean user tokens without the memory section, and what K = 1 and 3 add."""
    from bench_maps import EMBEDDED_TOKENIZER
    from gptdriver.language.prompts import PromptConfig, PromptEncoder
    from gptdriver.language.tokens import load_tokenizer

    encoders = {k: PromptEncoder(PromptConfig(memory_k=k), memory.experiences) for k in (1, 3)}
    costs = {}
    for name, tokenizer in (
        ("cl100k", load_tokenizer("cl100k")),
        ("embedded", load_tokenizer(str(EMBEDDED_TOKENIZER))),
    ):
        without = np.mean([len(tokenizer.encode(PromptEncoder().user_message(f.observation))) for f in frames])
        added = {
            k: float(np.mean([len(tokenizer.encode(encoder.user_message(f.observation))) for f in frames]) - without)
            for k, encoder in encoders.items()
        }
        costs[name] = (float(without), added)
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[30_000, 300_000])
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--keys", choices=["kinematic", "gaussian"], default="kinematic")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data", nargs="+", help="datasets to compare the memory baseline on, instead of timing the index"
    )
    parser.add_argument("--tune", nargs="+", help="datasets to choose k and the key weights on (held-out train scenes)")
    parser.add_argument("--resamples", type=int, default=2000)
    args = parser.parse_args()
    if args.data or args.tune:
        for path in args.data or []:
            compare_planners(path, args.seed, args.resamples)
        for path in args.tune or []:
            tune(path, args.seed, args.resamples)
        return
    make_keys = synthetic_keys if args.keys == "kinematic" else lambda count, rng: rng.normal(0, 1, (count, 20))
    try:
        from sklearn.neighbors import KDTree
    except ImportError:
        KDTree = None

    print(
        f"{'entries':>8} {'method':<14}{'build s':>9}{'val k=1 ms/q':>14}{'val k=16 ms/q':>15}"
        f"{'train k=16 ms/q':>17}{'one query ms':>14}"
    )
    for size in args.sizes:
        rng = np.random.default_rng(args.seed)
        raw = make_keys(size, rng)
        mean, spread = key_scale(raw)
        keys = (raw - mean) / spread
        scenes = np.arange(size) // SCENE_SIZE
        val = (make_keys(args.queries, rng) - mean) / spread
        val_scenes = np.full(args.queries, NO_SCENE)
        train_rows = rng.choice(size, args.queries, replace=False)
        train, train_scenes = keys[train_rows], scenes[train_rows]

        build, index = timed(NearestKeys, keys, scenes)
        val_1, _ = timed(index.search, val, val_scenes, 1)
        val_16, (found_16, _) = timed(index.search, val, val_scenes, 16)
        train_16, (found_train, _) = timed(index.search, train, train_scenes, 16)
        one = np.median([timed(index.search, val[i : i + 1], val_scenes[:1], 16)[0] for i in range(50)])
        print_row(size, "faiss flat", build, (val_1, val_16, train_16), one, args.queries)

        scan_1, _ = timed(numpy_scan, keys, scenes, val, val_scenes, 1)
        scan_16, scanned_16 = timed(numpy_scan, keys, scenes, val, val_scenes, 16)
        scan_train, scanned_train = timed(numpy_scan, keys, scenes, train, train_scenes, 16)
        scan_one = np.median(
            [timed(numpy_scan, keys, scenes, val[i : i + 1], val_scenes[:1], 16)[0] for i in range(50)]
        )
        print_row(size, "numpy scan", 0.0, (scan_1, scan_16, scan_train), scan_one, args.queries)
        agree = (found_16 == scanned_16).all(axis=1).mean(), (found_train == scanned_train).all(axis=1).mean()
        print(
            f"{'':>8} the index and the scan agree on {100 * agree[0]:.1f} % of val and "
            f"{100 * agree[1]:.1f} % of train queries"
        )

        if KDTree is not None:
            # The tree cannot exclude a scene either: train queries ask for k + 200, as the memory does.
            tree_build, tree = timed(KDTree, keys)
            tree_1, _ = timed(tree.query, val, 1)
            tree_16, _ = timed(tree.query, val, 16)
            tree_train, _ = timed(tree.query, train, 16 + SCENE_SIZE)
            tree_one = np.median([timed(tree.query, val[i : i + 1], 16)[0] for i in range(50)])
            print_row(size, "sklearn KDTree", tree_build, (tree_1, tree_16, tree_train), tree_one, args.queries)


if __name__ == "__main__":
    main()
