"""What weighing the meta actions costs and buys, against following the greedy meta action.

The same model plans the same frames twice in this process:

* greedy meta action (``plan --greedy-meta-action``): one answer, its trajectory after the meta
  action greedy decoding chose;
* weighed (the default): the thoughts up to ``Meta Action:``, every meta action scored, a
  trajectory after each likely one, and their belief-weighted mean.

It prints plans/s of each and their ratio, the model calls and tokens fed of each, how many
answers mixed several, and the average L2 (UniAD convention: the errors at 1, 2 and 3 s
averaged) with the shares of frames it improved and worsened.

    .venv/bin/python benchmarks/bench_meta_mixture.py --data corpus/all --frames 128 --threads 1
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planning_setup import add_planning_options, planning_setup, redecode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_planning_options(parser, frames=128)
    args = parser.parse_args()

    import torch

    from gptdriver.planners.lm.generation import DecodeStats

    setup = planning_setup(args)
    frames, observations, truth, planner = setup.frames, setup.observations, setup.truth, setup.planner
    backend = planner.backend
    print(f"{args.run}: {len(frames)} val frames of {args.data}, torch threads {torch.get_num_threads()}")

    def plan(weigh: bool) -> tuple[np.ndarray, float, DecodeStats]:
        redecode(planner, weigh_meta_actions=weigh)
        backend.stats = DecodeStats()
        started = time.perf_counter()
        plans = planner.plan(observations)
        seconds = time.perf_counter() - started
        trajectories = np.stack(
            [p.trajectory if p.valid else planner.fallback_trajectory(o) for p, o in zip(plans, observations)]
        )
        return trajectories, seconds, backend.stats

    plan(False)  # warm-up: the shared prefix cache, the allocator
    greedy, greedy_s, greedy_stats = plan(False)
    weighed, weighed_s, weighed_stats = plan(True)
    mixed = weighed_stats.weighed_answers

    def errors(trajectories) -> np.ndarray:
        return np.linalg.norm(trajectories - truth, axis=-1)[:, [1, 3, 5]].mean(axis=1)  # (N,)

    n = len(frames)
    print("way                   plans/s   avg L2 (m)   model calls   tokens fed")
    for name, trajectories, seconds, stats in (
        ("greedy meta action", greedy, greedy_s, greedy_stats),
        ("weighed meta actions", weighed, weighed_s, weighed_stats),
    ):
        print(
            f"{name:20s}  {n / seconds:7.2f}   {errors(trajectories).mean():10.3f}   "
            f"{stats.model_calls:11d}   {stats.fed_tokens:10,d}"
        )
    print(
        f"weighed costs {weighed_s / greedy_s:.1f}x greedy's time; "
        f"{mixed} of {n} answers mixed several; better on {np.mean(errors(weighed) < errors(greedy)):.0%} of frames, "
        f"worse on {np.mean(errors(weighed) > errors(greedy)):.0%}"
    )


if __name__ == "__main__":
    main()
