"""What shared-prefix attention for forks buys (planners/lm/shared_prefix.py), against copying
each fork's cache rows (the code before it), on the same frames in this process.

Forks come from the default decoding (a trajectory after each likely meta action) and, with
``--samples N`` (the demo plans with 4), from the samples after each. For each decoding the two
ways plan the frames in turn, ``--rounds`` times, and it prints:

* plans/s of each, from wall time and from this process's CPU time (one thread: CPU time is the
  work, whatever else the machine runs), the best of the rounds, and their ratio;
* whether the trajectories are identical (the merged softmax sums in another order, so they may
  differ in the last bits; it says by how much where they differ);
* the peak RSS of planning the frames each way, each in a child process of its own, from just
  after loading (the peak of a process cannot be reset).

    .venv/bin/python benchmarks/bench_shared_prefix.py --data corpus/all --frames 64
    .venv/bin/python benchmarks/bench_shared_prefix.py --data corpus/all --frames 64 --samples 4
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from planning_setup import add_planning_options, planning_setup, redecode


def peak_rss_mib() -> float:
    with open("/proc/self/status") as status:
        fields = dict(line.split(":", 1) for line in status if ":" in line)
    return int(fields["VmHWM"].split()[0]) / 1024


def plan_with(planner, observations, shared: bool) -> tuple[np.ndarray, float, float]:
    """(trajectories (N, 6, 2) ego frame metres, wall seconds, CPU seconds) of one way."""
    from gptdriver.planners.lm import shared_prefix

    supported = shared_prefix.supported
    if not shared:
        shared_prefix.supported = lambda model, cache: False
    try:
        wall, cpu = time.perf_counter(), time.process_time()
        plans = planner.plan(observations)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        shared_prefix.supported = supported
    trajectories = np.stack(
        [p.trajectory if p.valid else planner.fallback_trajectory(o) for p, o in zip(plans, observations)]
    )
    return trajectories, wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_planning_options(parser, frames=64)
    parser.add_argument("--samples", type=int, default=1, help="sampled trajectories after each meta action")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--rss-of", choices=["shared", "copied"], help=argparse.SUPPRESS)  # a child's job
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads or 1)
    setup = planning_setup(args)
    planner, observations = setup.planner, setup.observations
    redecode(planner, samples=args.samples)
    if args.rss_of:
        before = peak_rss_mib()
        plan_with(planner, observations, args.rss_of == "shared")
        print(json.dumps({"loaded": before, "planned": peak_rss_mib()}))
        return

    print(f"{args.run}: {len(observations)} val frames of {args.data}, default decoding, samples {args.samples}")
    best: dict[str, dict[str, float]] = {}
    answers: dict[str, np.ndarray] = {}
    for round_ in range(args.rounds):
        for way in ("shared", "copied"):
            trajectories, wall, cpu = plan_with(planner, observations, way == "shared")
            answers[way] = trajectories
            rates = {"wall": len(observations) / wall, "cpu": len(observations) / cpu}
            best[way] = {k: max(v, best.get(way, {}).get(k, 0.0)) for k, v in rates.items()}
            print(f"  round {round_ + 1}, {way}: {rates['wall']:.2f} plans/s wall, {rates['cpu']:.2f} CPU")
    for kind in ("wall", "cpu"):
        ratio = best["shared"][kind] / best["copied"][kind]
        print(
            f"best plans/s ({kind}): shared {best['shared'][kind]:.2f}, copied {best['copied'][kind]:.2f}: {ratio:.2f}x"
        )
    differ = np.abs(answers["shared"] - answers["copied"]).reshape(len(observations), -1).max(axis=1)
    print(
        f"identical trajectories: {int((differ == 0).sum())} of {len(observations)}"
        + (f" (the others differ by at most {differ.max():.2f} m)" if differ.any() else "")
    )
    script = Path(__file__).resolve()
    for way in ("shared", "copied"):
        child = subprocess.run(
            [sys.executable, str(script), *sys.argv[1:], "--rss-of", way], capture_output=True, text=True, check=True
        )
        rss = json.loads(child.stdout.strip().splitlines()[-1])
        print(f"peak RSS, {way}: {rss['planned']:.0f} MiB ({rss['loaded']:.0f} MiB after loading)")


if __name__ == "__main__":
    main()
