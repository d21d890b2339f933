"""Evaluation speed at nuScenes val size: vectorised evaluate_plans against the per-frame VAD-style reference.

Builds 6,019 synthetic frames with 40 objects each (objects all around the ego, some beyond the grid,
plans that often collide), then times:

* ``evaluate_plans`` for each convention and collision method (frames/s);
* the straightforward reference of tests/eval_vad_reference.py (cv2.fillPoly per object and step,
  skimage's ego polygon, loops over frames as VAD does) on a subset, per frame;

and prints the ratio, checking on the subset that both give the same per-step collisions.

    .venv/bin/python benchmarks/bench_metrics.py [--frames 6019] [--objects 40] [--reference-frames 300]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from eval_vad_reference import random_frames, random_plans, step_collisions  # noqa: E402
from gptdriver.evaluation.evaluate import evaluate_plans  # noqa: E402
from gptdriver.evaluation.metrics import Convention  # noqa: E402
from gptdriver.frames.plan import Plan  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6019)
    parser.add_argument("--objects", type=int, default=40)
    parser.add_argument("--reference-frames", type=int, default=300)
    args = parser.parse_args()

    started = time.perf_counter()
    frames = random_frames(args.frames, args.objects, seed=0)
    trajectories = random_plans(frames, seed=0)
    plans = {f.token: Plan(f.token, t) for f, t in zip(frames, trajectories)}
    print(f"built {len(frames)} frames x {args.objects} objects in {time.perf_counter() - started:.1f} s")

    timings = {}
    for convention in (Convention.UNIAD, Convention.STP3):
        for method in ("grid", "exact"):
            started = time.perf_counter()
            result = evaluate_plans(frames, plans, convention, method)
            seconds = time.perf_counter() - started
            timings[(convention.value, method)] = seconds
            print(
                f"evaluate_plans {convention.value:5s} {method:5s}: {seconds:6.2f} s, "
                f"{len(frames) / seconds:8.0f} frames/s "
                f"(collision avg {result.collision['avg']:.2f} %)"
            )

    subset = frames[: args.reference_frames]
    classes = Convention.STP3.occupancy_classes
    started = time.perf_counter()
    reference = np.array([step_collisions(f, t, classes)[0] for f, t in zip(subset, trajectories)])
    reference_per_frame = (time.perf_counter() - started) / len(subset)
    vectorised = evaluate_plans(subset, {f.token: plans[f.token] for f in subset}, "stp3", "grid").collision_steps
    same = np.array_equal(vectorised, reference)
    vectorised_per_frame = timings[("stp3", "grid")] / len(frames)
    print(
        f"per-frame reference (cv2.fillPoly + skimage, {len(subset)} frames): {1 / reference_per_frame:8.0f} frames/s; "
        f"whole val set would take {reference_per_frame * len(frames):.1f} s"
    )
    print(
        f"vectorised stp3 grid vs reference: {reference_per_frame / vectorised_per_frame:.1f}x faster "
        f"(the vectorised time includes L2, fallback, both trajectories and the breakdowns); "
        f"per-step collisions identical on the subset: {same}"
    )


if __name__ == "__main__":
    main()
