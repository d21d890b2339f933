"""The map's worth in open loop: lane-velocity against constant velocity, and what the map costs.

    .venv/bin/python benchmarks/bench_maps.py --data runs/maps/highway runs/maps/roundabout ...
        [--split all] [--resamples 2000] [--seed 0] [--time-maps] [--learned runs/maps/all]

For each dataset (one per environment), plans every frame of the split with constant velocity,
constant acceleration and lane-velocity (no learning, so every frame can be scored) and prints the
UniAD-convention L2 (m) and collision (%) averaged over 1/2/3 s, overall and for the turn commands,
and the lane-velocity minus constant-velocity difference of average L2 with a 95 % interval from a
paired bootstrap over scenes (frames of a scene are resampled together). Frames without a route
count for lane-velocity with the declared fallback (constant velocity), as everywhere.

``--learned DIR`` trains ego-mlp, object-mlp and context-mlp on DIR's train split (e.g. the four
environments merged) and compares them on its val split, per source, against the ego MLP.

It also prints the cost of the ``--map`` prompt section: the mean number of tokens it adds per
frame with GPT-3.5's cl100k tokenizer and with the shipped embedded model's tokenizer.
``--time-maps`` simulates one short scene per environment and times the map's construction.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from gptdriver.dataset import load_dataset
from gptdriver.evaluation.bootstrap import scene_spread
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.language.tokens import load_tokenizer
from gptdriver.planners.base import Planner
from gptdriver.planners.registry import fit_baseline, make_planner

PLANNERS = ("constant-velocity", "constant-acceleration", "lane-velocity")
LEARNED = ("ego-mlp", "object-mlp", "context-mlp")
EMBEDDED_TOKENIZER = Path(__file__).resolve().parents[1] / "src/gptdriver/checkpoints/embedded/model"


def token_cost(frames, tokenizers) -> dict[str, tuple[float, float, int]]:
    """Per tokenizer: the mean user tokens without the map, the mean the map adds, and what it adds
    to the (full) system message."""
    plain, mapped = PromptEncoder(PromptConfig()), PromptEncoder(PromptConfig(map_section=True))
    costs = {}
    for tokenizer in tokenizers:
        without = np.array([len(tokenizer.encode(plain.user_message(f.observation))) for f in frames])
        added = np.array([len(tokenizer.encode(mapped.user_message(f.observation))) for f in frames]) - without
        system = len(tokenizer.encode(mapped.system_message())) - len(tokenizer.encode(plain.system_message()))
        name = "embedded" if Path(tokenizer.name).exists() else tokenizer.name
        costs[name] = (float(without.mean()), float(added.mean()), system)
    return costs


def compare(frames, planners: dict[str, Planner], reference: str, resamples: int, seed: int) -> None:
    """Print each planner's UniAD L2 and collision on ``frames`` (overall and by command) and the
    difference of each to ``reference`` in average L2 with its scene-bootstrap interval."""
    results = {}
    for name, planner in planners.items():
        plans = {p.token: p for p in planner.plan(Planner.observations(frames))}
        results[name] = result = evaluate_plans(frames, plans, convention="uniad")
        by_command = "  ".join(
            f"{command} ({group.frames}) {group.l2['avg']:.2f} m / {group.collision['avg']:.2f} %"
            for command, group in result.by_command.items()
        )
        print(
            f"  {name:<22} L2 {result.l2['avg']:.3f} m  collision {result.collision['avg']:.2f} %  "
            f"invalid {result.invalid}   by command: {by_command}"
        )
    ordered = {reference: results[reference], **{n: r for n, r in results.items() if n != reference}}
    spread = scene_spread(ordered, {f.token: f.scene_id for f in frames}, resamples, seed)
    for name, row in spread.items():
        if row.l2_difference is not None:
            difference = row.l2_difference
            print(
                f"  {name} - {reference}, avg L2: {difference.mean:+.3f} m "
                f"(95 % scene bootstrap {difference.low:+.3f} .. {difference.high:+.3f})"
            )


def evaluate_dataset(path: str, split: str, resamples: int, seed: int, tokenizers) -> None:
    dataset = load_dataset(path)
    frames = [f for f in dataset.split(split) if f.truth.future_mask.all()]
    with_route = sum(1 for f in frames if f.observation.road_map is not None and f.observation.road_map.route)
    print(f"\n{path}: {len(frames)} frames in {len({f.scene_id for f in frames})} scenes, {with_route} with a route")
    compare(frames, {name: make_planner(name) for name in PLANNERS}, "constant-velocity", resamples, seed)
    for name, (without, added, system) in token_cost(frames, tokenizers).items():
        print(
            f"  --map adds {added:.1f} user tokens per frame to {without:.1f} ({name}), "
            f"{system} to the full system message"
        )


def compare_learned(path: str, resamples: int, seed: int) -> None:
    dataset = load_dataset(path)
    train = dataset.split("train")
    val = [f for f in dataset.split("val") if f.truth.future_mask.all()]
    print(f"\n{path}: learned planners trained on {len(train)} train frames, compared on {len(val)} val frames")
    planners = {"constant-velocity": make_planner("constant-velocity"), "lane-velocity": make_planner("lane-velocity")}
    for name in LEARNED:
        started = time.perf_counter()
        planners[name] = fit_baseline(name, train, seed=seed)
        print(f"  trained {name} in {time.perf_counter() - started:.1f} s")
    sources = sorted({f.source for f in val})
    for source in ["all", *sources] if len(sources) > 1 else sources:
        frames = [f for f in val if source in ("all", f.source)]
        print(f" {source}: {len(frames)} frames in {len({f.scene_id for f in frames})} scenes")
        compare(frames, planners, "ego-mlp", resamples, seed)


def time_maps() -> None:
    import gptdriver.sources.highway.convert as convert
    from gptdriver.sources.highway.config import SimulationConfig
    from gptdriver.sources.highway.simulate import simulate_scene

    real = convert.road_map_at
    spent = []

    def timed(*args, **kwargs):
        started = time.perf_counter()
        result = real(*args, **kwargs)
        spent.append(time.perf_counter() - started)
        return result

    convert.road_map_at = timed
    print("\nmap construction per frame:")
    for env in ("highway", "merge", "roundabout", "intersection"):
        spent.clear()
        started = time.perf_counter()
        result = simulate_scene(SimulationConfig(env=env, scenes=1, duration=15.0).resolved(), 0)
        total = time.perf_counter() - started
        lanes = np.mean([len(f.observation.road_map.lanes) for f in result.frames])
        points = np.mean([sum(len(lane.centreline) for lane in f.observation.road_map.lanes) for f in result.frames])
        print(
            f"  {env:<13} {1000 * np.mean(spent):.2f} ms per map ({len(spent)} maps, {100 * sum(spent) / total:.1f} % "
            f"of the scene's simulation), {lanes:.1f} lanes and {points:.0f} points per map"
        )
    convert.road_map_at = real


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", default=[])
    parser.add_argument("--split", default="all")
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-maps", action="store_true")
    parser.add_argument("--learned", default=None, help="a dataset to train and compare the MLPs on")
    args = parser.parse_args()
    tokenizers = [load_tokenizer("cl100k"), load_tokenizer(str(EMBEDDED_TOKENIZER))]
    for path in args.data:
        evaluate_dataset(path, args.split, args.resamples, args.seed, tokenizers)
    if args.learned:
        compare_learned(args.learned, args.resamples, args.seed)
    if args.time_maps:
        time_maps()


if __name__ == "__main__":
    main()
