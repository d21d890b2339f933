"""What `plan --samples K` costs and buys: the median of K sampled trajectories against greedy.

Three ways to plan the same frames with the same model, in this process:

* greedy: one answer per frame (the default);
* forked: ``TrajectorySampling(K)``; the reasoning is decoded once, then each row forks into K rows
  that copy its KV cache and sample only the trajectory;
* naive baseline: K separate sampled decodes per frame (reasoning and prompt decoded K times), the
  way a server without forking would do it (e.g. K requests at temperature T).

It prints plans/s of each, the forked/naive speed ratio, and the average L2 (UniAD convention:
the errors at 1, 2 and 3 s averaged) of greedy, of the forked median, and
of a single sample, so the trade of time for accuracy is on one screen.

    .venv/bin/python benchmarks/bench_trajectory_sampling.py --data corpus/all --frames 64 --samples 8
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planning_setup import add_planning_options, planning_setup


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_planning_options(parser, frames=64)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--temperature", type=float, default=0.6)
    args = parser.parse_args()

    import torch

    from gptdriver.language.consensus import median_trajectory
    from gptdriver.planners.lm.generation import TrajectorySampling

    setup = planning_setup(args)
    frames, observations, truth, planner = setup.frames, setup.observations, setup.truth, setup.planner
    backend = planner.backend
    print(
        f"{args.run}: {len(frames)} val frames of {args.data}, {args.samples} samples at temperature "
        f"{args.temperature}, torch threads {torch.get_num_threads()}"
    )

    def plan(sampling) -> tuple[np.ndarray, float]:
        backend.sampling = sampling
        started = time.perf_counter()
        plans = []
        for i in range(0, len(observations), backend.decoding.batch_size):
            plans += planner.plan(observations[i : i + backend.decoding.batch_size])
        seconds = time.perf_counter() - started
        return np.stack(
            [p.trajectory if p.valid else planner.fallback_trajectory(o) for p, o in zip(plans, observations)]
        ), seconds

    plan(None)  # warm-up: the shared prefix cache, the allocator
    greedy, greedy_s = plan(None)
    forked, forked_s = plan(TrajectorySampling(args.samples, args.temperature, seed=0))
    singles, naive_s = [], 0.0
    for sample in range(args.samples):
        trajectories, seconds = plan(TrajectorySampling(1, args.temperature, seed=sample))
        singles.append(trajectories)
        naive_s += seconds
    backend.sampling = None

    def l2(trajectories) -> float:
        errors = np.linalg.norm(trajectories - truth, axis=-1)  # (N, 6)
        return float(errors[:, [1, 3, 5]].mean())

    n = len(frames)
    print("way                         plans/s   avg L2 (m)")
    print(f"greedy                      {n / greedy_s:7.2f}   {l2(greedy):.3f}")
    print(f"forked median of {args.samples:<3d}        {n / forked_s:7.2f}   {l2(forked):.3f}")
    print(
        f"naive: {args.samples} separate decodes    {n / naive_s:7.2f}   "
        f"{l2(median_trajectory(singles)):.3f} (median), "
        f"{np.mean([l2(s) for s in singles]):.3f} (one sample)"
    )
    print(f"forked / naive speed: {naive_s / forked_s:.2f}x; forked costs {forked_s / greedy_s:.1f}x greedy's time")


if __name__ == "__main__":
    main()
