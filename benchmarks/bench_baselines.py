"""Training time and open-loop accuracy of the ego-status baselines on one dataset.

    .venv/bin/python benchmarks/bench_baselines.py --data runs/ngsim [--seed 0] [--losses l1 l2]

Trains every baseline on the train split (the MLPs with each loss asked for) and prints, per
planner, the training time and the val-split L2 in metres: UniAD style (the error at 1 s, 2 s,
3 s) and ST-P3 style (the mean error up to 1 s, 2 s, 3 s), over frames with all 6 future steps.
Ratios are against constant-velocity, measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gptdriver.dataset import load_dataset
from gptdriver.evaluation.metrics import l2_by_horizon
from gptdriver.frames.geometry import l2_per_step
from gptdriver.planners.base import Planner
from gptdriver.planners.registry import baseline_names, fit_baseline, make_planner, planner_spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--losses", nargs="+", default=["l1", "l2"], choices=["l1", "l2"])
    args = parser.parse_args()

    dataset = load_dataset(args.data)
    train = dataset.split("train")
    val = [f for f in dataset.split("val") if f.truth.future_mask.all()]
    truth = np.array([f.truth.future for f in val])
    print(f"{args.data}: {len(train)} train frames, {len(val)} val frames with a full future")
    print(f"{'planner':<24}{'train s':>8}{'epochs':>8}  {'UniAD L2 1/2/3 s':<20}{'ST-P3 L2 1/2/3/avg':<26}{'vs CV':>6}")
    reference = None
    for name in baseline_names():
        for loss in args.losses if planner_spec(name).epochs else [None]:
            started = time.perf_counter()
            if loss is None:
                planner = fit_baseline(name, train)
            else:
                planner = make_planner(name, seed=args.seed, loss=loss).fit(train)
            seconds = time.perf_counter() - started
            planned = np.array([p.trajectory for p in planner.plan(Planner.observations(val))])
            errors = l2_per_step(planned, truth)
            uniad, stp3 = (list(l2_by_horizon(errors, convention).values()) for convention in ("uniad", "stp3"))
            reference = stp3[-1] if reference is None else reference
            epochs = str(planner.training.epochs) if loss else "-"
            label = name if loss is None else f"{name} ({loss})"
            print(
                f"{label:<24}{seconds:>8.2f}{epochs:>8}  {'/'.join(f'{v:.2f}' for v in uniad[:3]):<20}"
                f"{'/'.join(f'{v:.2f}' for v in stp3):<26}{stp3[-1] / reference:>6.2f}"
            )


if __name__ == "__main__":
    main()
