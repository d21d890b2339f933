"""Closed-loop comparison in DiLu's setting, and how fast episodes run.

Drives the same episodes (DiLu preset: highway-v0, 4 lanes, density 2.0, 15 vehicles, 30 s) with
the IDM expert, the analytic baselines and a trained ego-mlp, then prints one table of success
rate, progress, speed, TTC and comfort, plus the published DiLu numbers. Timing: seconds per
episode for each planner, and the speed-up of parallel workers over one process on the same
episodes, measured here.

    .venv/bin/python benchmarks/bench_closedloop.py --episodes 10 --out runs/bench-closedloop
    .venv/bin/python benchmarks/bench_closedloop.py --ego-mlp runs/ego-mlp   # a model saved by `baseline --save`

Without ``--ego-mlp`` an ego-mlp is trained first on scenes simulated with the same traffic (other
seeds than the episodes'), as ``gptdriver simulate`` + ``gptdriver baseline ego-mlp --save`` would.
Runs resume: rerunning into the same ``--out`` skips episodes already driven.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from gptdriver.closedloop.runner import (
    DILU_REFERENCE,
    ClosedLoopConfig,
    comparison_table,
    episode_config,
    run_closed_loop,
)


def train_ego_mlp(out: Path, scenes: int, seed: int, workers: int) -> Path:
    """Simulate DiLu-traffic scenes and save an ego-mlp trained on them; returns its directory."""
    from gptdriver.dataset import load_dataset
    from gptdriver.planners.registry import fit_baseline
    from gptdriver.sources.highway.config import SimulationConfig
    from gptdriver.sources.highway.simulate import simulate_dataset

    model_dir = out / "ego-mlp-model"
    if (model_dir / "config.json").is_file():
        return model_dir
    data_dir = out / "ego-mlp-data"
    if not data_dir.is_dir():
        config = SimulationConfig(
            env="highway", scenes=scenes, seed=seed, lanes=4, vehicles_count=15, vehicles_density=2.0
        )
        simulate_dataset(config, data_dir, workers=workers)
    planner = fit_baseline("ego-mlp", load_dataset(data_dir).split("train"), seed=seed, progress=True)
    planner.save_pretrained(model_dir)
    return model_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--duration", type=float, default=None, help="seconds per episode (default: the preset's 30)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--ego-mlp", type=Path, default=None, help="a saved ego-mlp directory")
    parser.add_argument("--train-scenes", type=int, default=60, help="scenes to simulate for ego-mlp training")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-closedloop"))
    args = parser.parse_args()

    settings = episode_config(preset="dilu", duration_s=args.duration)
    ego_mlp = args.ego_mlp or train_ego_mlp(args.out, args.train_scenes, seed=args.seed + 1000, workers=args.workers)
    planners = {
        "idm (expert)": "idm",
        "constant-velocity": "baseline:constant-velocity",
        "constant-acceleration": "baseline:constant-acceleration",
        "ego-mlp": str(ego_mlp),
    }
    reports, seconds = {}, {}
    for name, spec in planners.items():
        run = ClosedLoopConfig(planner=spec, episode=settings, seed=args.seed)
        started = time.perf_counter()
        reports[name] = run_closed_loop(run, args.episodes, args.out / name.split()[0], workers=args.workers)
        seconds[name] = time.perf_counter() - started

    print(
        f"\n{args.episodes} episodes, DiLu preset ({settings.duration_s:g} s, highway, 4 lanes, "
        "density 2.0, 15 vehicles)\n"
    )
    print(comparison_table(reports))
    print("Published (DiLu paper): " + ", ".join(f"{k} {v:.0%}" for k, v in DILU_REFERENCE.items()))
    print("\nwall time per planner (resumed runs count only the episodes driven now):")
    for name, wall in seconds.items():
        print(f"  {name:24s} {wall:7.1f} s")

    # Parallel speed-up on fresh episodes of one cheap planner: 1 process vs --workers, same
    # episodes. Each worker is a fresh interpreter (a few seconds of imports), counted here.
    if args.workers > 1:
        count = 4 * args.workers
        run = ClosedLoopConfig(planner="baseline:constant-velocity", episode=settings, seed=args.seed + 7)
        timings = {}
        for workers in (1, args.workers):
            target = args.out / f"speed-{workers}-workers-{time.time_ns()}"
            started = time.perf_counter()
            run_closed_loop(run, count, target, workers=workers, show_progress=False)
            timings[workers] = time.perf_counter() - started
        episode_steps = (2 + settings.duration_s) * settings.simulation_frequency
        per_episode = timings[1] / count
        print(
            f"\nspeed: {per_episode:.2f} s per {settings.duration_s:g} s episode in one process "
            f"(up to {episode_steps / per_episode:.0f} simulation steps/s; episodes end early at collisions); "
            f"{args.workers} workers: {timings[1] / timings[args.workers]:.2f}x the speed of one on {count} episodes"
        )


if __name__ == "__main__":
    main()
