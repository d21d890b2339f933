"""Whole planning runs with worker processes: how many batches a round should give each worker.

``plan --workers N`` plans in rounds; each round splits its frames into one shard per worker and
waits for the slowest. This plans the same even spread of a dataset's val split the way ``plan``
does (the library's ``plan_split``, the workers' start included), with one worker, and with two
workers given 1 and ``BATCHES_PER_WORKER_ROUND`` batches a round, greedy with reasoning and the
trajectory alone. It prints plans/s, the ratio against one batch a round, how many answers are
the same text, and the avg L2 of each.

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
    from gptdriver.planners import workers
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.spec import parse_model_spec
    from gptdriver.planners.split_planning import plan_split

    frames = even_spread(load_dataset(args.data).split("val"), args.frames)
    spec = parse_model_spec(args.run)
    shipped_round = workers.BATCHES_PER_WORKER_ROUND
    modes = {
        "greedy with reasoning": (DecodingConfig(dtype=args.dtype, weigh_meta_actions=False), True),
        "trajectory only": (DecodingConfig(dtype=args.dtype), False),
    }
    arms = [("1 worker", 1, shipped_round), ("2 workers, 1 batch a round", 2, 1)]
    arms.append((f"2 workers, {shipped_round} batches a round", 2, shipped_round))
    print(f"{len(frames)} val frames of {args.data}, model {args.run}, dtype {args.dtype}")
    with tempfile.TemporaryDirectory() as scratch:
        for mode, (decoding, reasoning) in modes.items():
            texts, base_rate = {}, None
            for label, count, batches in arms:
                workers.BATCHES_PER_WORKER_ROUND = batches
                out = Path(scratch) / f"{mode}-{label}.jsonl".replace(" ", "_")
                started = time.perf_counter()
                planning = plan_split(spec, frames, out, decoding, reasoning=reasoning, workers=count)
                rate = len(frames) / (time.perf_counter() - started)
                plans = read_predictions(out)
                texts[label] = {token: plan.text for token, plan in plans.items()}
                l2 = evaluate_plans(frames, plans).overall.l2["avg"]
                base_rate = rate if batches == 1 else base_rate
                ratio = f", {rate / base_rate:.2f}x one batch a round" if base_rate and batches != 1 else ""
                same = sum(texts[label][t] == texts[arms[0][0]][t] for t in texts[label])
                print(
                    f"{mode}, {label}: {rate:.1f} plans/s{ratio}; avg L2 {l2:.3f} m; "
                    f"{same} of {len(frames)} texts as one worker's ({planning.valid} valid)"
                )
    workers.BATCHES_PER_WORKER_ROUND = shipped_round


if __name__ == "__main__":
    main()
