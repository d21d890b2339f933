"""Whole planning runs with worker processes: this process among the workers, and chunks of a batch.

``plan --workers N`` plans in rounds of ``BATCHES_PER_WORKER_ROUND`` batches a worker. Before
2026-12-25 each round was split into one even shard per worker process, N processes were started,
and the round waited for the slowest. Now this process plans too (N - 1 processes start), and each
batch of a round goes to whichever planner is free: while a worker starts, this process plans alone.
This plans the same even spread of a dataset's val split with one process, the way before (two
processes, even shards) and the way now (``plan_split``, as ``plan`` calls it), greedy with reasoning
and the trajectory alone, the workers' start included. It prints plans/s, the ratio of now against
before, how many answers are the same text as one process's, and the avg L2 of each.

    .venv/bin/python benchmarks/bench_plan_workers.py --data DATA --frames 640
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from planning_setup import add_whole_plan_options


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_whole_plan_options(parser, frames=640)
    args = parser.parse_args()

    from gptdriver.dataset import even_spread, load_dataset
    from gptdriver.dataset.predictions import read_predictions
    from gptdriver.evaluation.evaluate import evaluate_plans
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.planning import plan_to_file
    from gptdriver.planners.spec import language_planner_loader, parse_model_spec
    from gptdriver.planners.split_planning import plan_split
    from gptdriver.planners.workers import BATCHES_PER_WORKER_ROUND, PlannerPool

    frames = even_spread(load_dataset(args.data).split("val"), args.frames)
    spec = parse_model_spec(args.run)
    modes = {
        "greedy with reasoning": (DecodingConfig(dtype=args.dtype, weigh_meta_actions=False), True),
        "trajectory only": (DecodingConfig(dtype=args.dtype), False),
    }

    def even_shards(decoding, reasoning, out):  # the way before: two processes, one even shard each a round
        loader = language_planner_loader(spec, decoding, reasoning=reasoning)
        with PlannerPool(loader, 2) as pool:
            plan_to_file(pool, frames, out, batch_size=decoding.batch_size * 2 * BATCHES_PER_WORKER_ROUND)

    arms = {
        "1 process": lambda decoding, reasoning, out: plan_split(
            spec, frames, out, decoding, reasoning=reasoning, workers=1
        ),
        "2 processes, even shards (before)": even_shards,
        "this process + 1, chunks of a batch (now)": lambda decoding, reasoning, out: plan_split(
            spec, frames, out, decoding, reasoning=reasoning, workers=2
        ),
    }
    print(f"{len(frames)} val frames of {args.data}, model {args.run}, dtype {args.dtype}")
    with tempfile.TemporaryDirectory() as scratch:
        for mode, (decoding, reasoning) in modes.items():
            texts, rates = {}, {}
            for label, run in arms.items():
                out = Path(scratch) / f"{mode}-{label}.jsonl".replace(" ", "_")
                started = time.perf_counter()
                run(decoding, reasoning, out)
                rates[label] = len(frames) / (time.perf_counter() - started)
                plans = read_predictions(out)
                texts[label] = {token: plan.text for token, plan in plans.items()}
                l2 = evaluate_plans(frames, plans).overall.l2["avg"]
                same = sum(texts[label][t] == texts["1 process"][t] for t in texts[label])
                print(
                    f"{mode}, {label}: {rates[label]:.1f} plans/s; avg L2 {l2:.3f} m; "
                    f"{same} of {len(frames)} texts as one process's"
                )
            before, now = rates["2 processes, even shards (before)"], rates["this process + 1, chunks of a batch (now)"]
            print(f"{mode}: now / before {now / before:.2f}x")


if __name__ == "__main__":
    main()
