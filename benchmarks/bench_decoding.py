"""How fast the language planner plans, against the speed targets, and against other code.

Measures, on an even spread of a dataset's val split, with a run's model (default: the shipped
checkpoint) in float32:

* batched plans/s (``--batch-size``, default 16 as ``plan``'s): the default decoding (reasoning,
  weighed meta actions), greedy with reasoning, and the trajectory alone;
* single-frame latency (batch 1), p50 and p95: the trajectory alone, greedy reasoning, default;
* the trajectory alone, batched, with 1 and with 2 torch threads, and where the two threads' time
  goes (``torch.profiler``'s top operators); and one linear layer at a decoding step's size and at
  a prefill's, with 1 and 2 threads; with the load average before and after, since threads that
  wait for each other at every operation suffer most from other work on the machine;
* two worker processes (``plan --workers 2``) against one, over the same frames, start included;
* the generation efficiency: plans/s x tokens fed through the model per plan / the raw forward
  throughput of the same model on a batch of prompts (1 = decoding as fast as one big forward);
* the peak RSS of this process.

Each rate is from wall time and, alongside, from this process's CPU time (one thread: CPU time is
the work, whatever else the machine runs). ``--against SRC`` runs the same measurements with the
package sources in SRC (for example ``git worktree add /tmp/before HEAD~3`` and ``--against
/tmp/before/src``), and ``--against-dtype D`` with the model in dtype D, in a child process, right
after, and prints the ratios.

    .venv/bin/python benchmarks/bench_decoding.py --data DATA
    .venv/bin/python benchmarks/bench_decoding.py --data DATA --frames 64 --against /tmp/before/src
    .venv/bin/python benchmarks/bench_decoding.py --data DATA --dtype bfloat16 --against-dtype float32
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from planning_setup import add_planning_options, planning_setup, redecode

TARGETS = {  # issue targets on a 2-core CPU: (figure, direction, value)
    "default_plans_per_s": (">=", 8.0),
    "greedy_reasoning_plans_per_s": (">=", 20.0),
    "trajectory_plans_per_s": (">=", 50.0),
    "single_trajectory_p50_ms": ("<=", 100.0),
    "single_reasoning_p50_ms": ("<=", 250.0),
    "peak_rss_mib": ("<=", 1024.0),
}


def configure(planner, reasoning: bool, weigh: bool, batch: int) -> None:
    planner.reasoning = reasoning
    redecode(planner, weigh_meta_actions=weigh, batch_size=batch)


def timed(planner, observations, batch: int) -> dict:
    """Plan all observations in calls of ``batch``: rates and per-call latencies."""
    latencies, plans = [], []
    wall, cpu = time.perf_counter(), time.process_time()
    for start in range(0, len(observations), batch):
        started = time.perf_counter()
        plans += planner.plan(observations[start : start + batch])
        latencies.append(time.perf_counter() - started)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {
        "plans_per_s": len(plans) / wall,
        "cpu_plans_per_s": len(plans) / cpu,
        "p50_ms": 1000 * float(np.percentile(latencies, 50)),
        "p95_ms": 1000 * float(np.percentile(latencies, 95)),
        "valid": float(np.mean([p.valid for p in plans])),
        "tokens_per_plan": float(np.mean([p.prompt_tokens + p.completion_tokens for p in plans])),
    }


def raw_forward_tokens_per_s(planner, observations) -> float:
    """One forward pass over 32 prompts cut to the same length (no cache, no padding)."""
    import torch

    from gptdriver.language.chat import chat_prompt
    from gptdriver.planners.lm.templates import prompt_ids

    ids = [
        prompt_ids(planner.backend.tokenizer, chat_prompt(o, planner.encoder, reasoning=True))
        for o in observations[:32]
    ]
    batch = torch.tensor([i[: min(map(len, ids))] for i in ids])
    best = float("inf")
    with torch.inference_mode():
        for _ in range(3):
            started = time.perf_counter()
            planner.backend.model(input_ids=batch, logits_to_keep=1)
            best = min(best, time.perf_counter() - started)
    return batch.numel() / best


def thread_profile(planner, observations, threads: int) -> tuple[dict, list[tuple[str, float]]]:
    import torch
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(threads)
    planner.backend.threads = threads
    configure(planner, False, False, 32)
    figures = timed(planner, observations, 32)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        planner.plan(observations[:32])
    top = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:5]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    return figures, [(e.key, e.self_cpu_time_total / total) for e in top]


def linear_gflops(rows: int, threads: int) -> float:
    """GFLOP/s of one SwiGLU-sized linear layer of the embedded model (256 -> 688) on ``rows``
    tokens: a decoding step's size (32) or a prefill's (8,000)."""
    import torch

    torch.set_num_threads(threads)
    x, weight = torch.randn(rows, 256), torch.randn(688, 256)
    repeats = max(3, 20_000 // rows)
    torch.nn.functional.linear(x, weight)
    started = time.perf_counter()
    for _ in range(repeats):
        torch.nn.functional.linear(x, weight)
    return 2 * rows * 256 * 688 * repeats / (time.perf_counter() - started) / 1e9


def workers_rate(args, observations) -> float | None:
    """Plans/s of two worker processes over the frames, their start included (None: this code
    has no worker pool)."""
    try:
        from gptdriver.planners.lm.decoding import DecodingConfig
        from gptdriver.planners.spec import language_planner_loader
        from gptdriver.planners.workers import PlannerPool
    except ImportError:
        return None
    started = time.perf_counter()
    with PlannerPool(
        language_planner_loader(args.run, DecodingConfig(dtype=args.dtype), reasoning=False), workers=2
    ) as pool:
        for start in range(0, len(observations), 64):
            pool.plan(observations[start : start + 64])
    return len(observations) / (time.perf_counter() - started)


def measure(args) -> dict:
    import torch

    setup = planning_setup(args)
    planner, observations = setup.planner, setup.observations
    torch.set_num_threads(1)
    if hasattr(planner.backend, "threads"):
        planner.backend.threads = 1
    figures: dict = {"frames": len(observations), "load_before": os.getloadavg()[0]}
    planner.plan(observations[:2])  # warm-up: the shared prefix cache, the allocator
    for name, reasoning, weigh in (
        ("default", True, True),
        ("greedy_reasoning", True, False),
        ("trajectory", False, False),
    ):
        configure(planner, reasoning, weigh, args.batch_size)
        batched = timed(planner, observations, args.batch_size)
        figures[f"{name}_plans_per_s"] = batched["plans_per_s"]
        figures[f"{name}_cpu_plans_per_s"] = batched["cpu_plans_per_s"]
        figures[f"{name}_tokens_per_plan"] = batched["tokens_per_plan"]
        figures[f"{name}_valid"] = batched["valid"]
        configure(planner, reasoning, weigh, 1)
        single = timed(planner, observations[: args.single_frames], 1)
        figures[f"single_{name}_p50_ms"] = single["p50_ms"]
        figures[f"single_{name}_p95_ms"] = single["p95_ms"]
    figures["single_reasoning_p50_ms"] = figures["single_default_p50_ms"]
    figures["raw_forward_tokens_per_s"] = raw_forward_tokens_per_s(planner, observations)
    for name in ("default", "greedy_reasoning", "trajectory"):
        # Tokens a plan computes: its prompt and answer (the weighed branches only add to it).
        figures[f"{name}_efficiency"] = (
            figures[f"{name}_plans_per_s"] * figures[f"{name}_tokens_per_plan"] / figures["raw_forward_tokens_per_s"]
        )
    for threads in (1, 2):
        threaded, top = thread_profile(planner, observations, threads)
        figures[f"trajectory_{threads}_threads_plans_per_s"] = threaded["plans_per_s"]
        figures[f"trajectory_{threads}_threads_top_ops"] = top
    for rows in (32, 8000):
        for threads in (1, 2):
            figures[f"linear_{rows}_rows_{threads}_threads_gflops"] = linear_gflops(rows, threads)
    torch.set_num_threads(1)
    figures["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    figures["trajectory_2_workers_plans_per_s"] = workers_rate(args, observations)
    figures["load_after"] = os.getloadavg()[0]
    return figures


def report(figures: dict, against: dict | None) -> None:
    print(
        f"{figures['frames']} val frames; load average {figures['load_before']:.2f} before, "
        f"{figures['load_after']:.2f} after"
    )
    print(f"{'figure':40s} {'value':>10s} {'target':>10s}" + ("   against   ratio" if against else ""))
    for key, value in figures.items():
        if key in ("frames", "load_before", "load_after") or isinstance(value, list) or value is None:
            continue
        target = TARGETS.get(key)
        line = f"{key:40s} {value:10.2f} {(target[0] + ' ' + format(target[1], 'g')) if target else '':>10s}"
        if against and isinstance(against.get(key), (int, float)):
            line += f"   {against[key]:7.2f}   {value / against[key]:5.2f}x"
        print(line)
    for threads in (1, 2):
        ops = ", ".join(f"{name} {share:.0%}" for name, share in figures[f"trajectory_{threads}_threads_top_ops"])
        print(f"{threads} thread(s), trajectory only, where the operator time goes: {ops}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_planning_options(parser, frames=64)
    parser.add_argument("--single-frames", type=int, default=16, help="frames planned one at a time for the latencies")
    parser.add_argument(
        "--batch-size", type=int, default=16, help="frames decoded together, batched (plan's default: 16)"
    )
    parser.add_argument(
        "--against", type=Path, default=None, help="package sources (a src/ folder) to measure too, for ratios"
    )
    parser.add_argument(
        "--against-dtype", default=None, help="measure this dtype too (float32 against --dtype bfloat16), for ratios"
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = parser.parse_args()
    figures = measure(args)
    if args.json:
        print(json.dumps(figures))
        return
    against = None
    if args.against is not None or args.against_dtype is not None:
        command = [
            sys.executable,
            __file__,
            "--data",
            str(args.data),
            "--run",
            args.run,
            "--frames",
            str(args.frames),
            "--single-frames",
            str(args.single_frames),
            "--batch-size",
            str(args.batch_size),
            "--dtype",
            args.against_dtype or args.dtype,
            "--json",
        ]
        sources = args.against.resolve() if args.against is not None else Path(__file__).parents[1] / "src"
        environment = {**os.environ, "PYTHONPATH": str(sources)}
        printed = subprocess.run(command, env=environment, check=True, capture_output=True, text=True).stdout
        against = json.loads(printed.strip().splitlines()[-1])
    report(figures, against)


if __name__ == "__main__":
    main()
