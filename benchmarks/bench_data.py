"""How fast the highway-env source simulates, and how fast the store loads a 10,000-frame dataset.

    .venv/bin/python benchmarks/bench_data.py [--scenes 2] [--duration 12] [--frames 10000]

Prints simulated frames/s per environment (one process, default traffic) with the traffic density
it gave, then frames/s loading a dataset of about ``--frames`` frames (simulated frames replicated
under new tokens and scene ids), against the bare Parquet read in the same process as a baseline.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import pyarrow.parquet as pq

from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.frames.types import Frame
from gptdriver.reports.dataset_info import neighbour_counts
from gptdriver.sources.highway.config import ENVIRONMENTS, SimulationConfig
from gptdriver.sources.highway.simulate import simulate_scene


def _relabel(frame: Frame, copy: int) -> Frame:
    observation = replace(frame.observation, token=f"{frame.token}-c{copy}", scene_id=f"{frame.scene_id}-c{copy}")
    return Frame(observation=observation, truth=frame.truth)


def bench_simulation(scenes: int, duration: float) -> list[Frame]:
    print(f"simulation: {scenes} scene(s) of {duration:g} s per environment, one process, default traffic")
    frames: list[Frame] = []
    for env in ENVIRONMENTS:
        config = SimulationConfig(env=env, scenes=scenes, duration=duration).resolved()
        start = time.perf_counter()
        made = [frame for scene in range(scenes) for frame in simulate_scene(config, scene).frames]
        seconds = time.perf_counter() - start
        neighbours = neighbour_counts(made).mean() if made else 0.0
        print(
            f"  {env:<12} {len(made):4d} frames in {seconds:6.1f} s = {len(made) / seconds:6.1f} frames/s "
            f"(neighbours within 30 m: {neighbours:.2f} per frame)"
        )
        frames += made
    return frames


def bench_load(frames: list[Frame], target: int) -> None:
    copies = max(1, -(-target // len(frames)))
    many = [_relabel(frame, copy) for copy in range(copies) for frame in frames]
    objects = sum(len(frame.objects) for frame in many)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ds"
        start = time.perf_counter()
        write_dataset(path, many, source="bench")
        write_seconds = time.perf_counter() - start

        start = time.perf_counter()
        pq.read_table(path / "frames.parquet")
        raw_seconds = time.perf_counter() - start

        start = time.perf_counter()
        loaded = load_dataset(path)
        load_seconds = time.perf_counter() - start
    assert len(loaded.frames) == len(many)
    print(f"store: {len(many)} frames ({objects} objects)")
    print(f"  write               {write_seconds:6.2f} s = {len(many) / write_seconds:8.0f} frames/s")
    print(f"  bare Parquet read   {raw_seconds:6.2f} s = {len(many) / raw_seconds:8.0f} frames/s (baseline)")
    print(
        f"  load_dataset        {load_seconds:6.2f} s = {len(many) / load_seconds:8.0f} frames/s "
        f"({load_seconds / raw_seconds:.0f}x the bare read: building and validating Frames)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=2, help="scenes per environment")
    parser.add_argument("--duration", type=float, default=12.0, help="seconds per scene")
    parser.add_argument("--frames", type=int, default=10_000, help="frames in the load benchmark")
    args = parser.parse_args(argv)
    frames = bench_simulation(args.scenes, args.duration)
    bench_load(frames, args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
