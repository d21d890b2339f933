"""How to spend a few CPU cores on training: threads in one process, or one process per core (DDP).

Runs ``gptdriver train`` on the same data for the same number of optimizer steps in three layouts
and prints each one's training tokens/s (as ``metrics.json`` reports it: non-padding tokens, all
processes together, evaluations left out) and its ratio to the first layout:

1. one process, torch's default threads;
2. one process, one thread;
3. ``torchrun --nproc_per_node N``: N processes of one thread each, the batch split across them
   (gloo DDP; the effective batch stays ``--batch-size``).

    .venv/bin/python benchmarks/bench_training_processes.py --data runs/highway --steps 30

Measured on the 2-core machine (3.6 M parameters, batch 8, 40 steps, the default demo's data): one
process with its default 2 threads 4,247 tokens/s; one thread 4,034 (0.95x); two one-thread
processes 4,214 (0.99x). On two cores the layout hardly matters; the batch size does more.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def train_tokens_per_second(command: list[str], run_dir: Path) -> float:
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.loads((run_dir / "metrics.json").read_text())["train_tokens_per_second"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=30, help="Optimizer steps per layout.")
    parser.add_argument("--batch-size", type=int, default=8, help="Examples per step, all processes together.")
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 2)
    args = parser.parse_args()
    if args.batch_size % args.processes:
        parser.error("--batch-size must divide evenly among --processes")

    from gptdriver.dataset import load_dataset

    # --epochs is how the CLI bounds a run; pick the share of an epoch that makes --steps steps.
    frames = len(load_dataset(args.data).split("train"))
    epochs = args.steps * args.batch_size / frames
    gptdriver = shutil.which("gptdriver") or str(Path(sys.executable).with_name("gptdriver"))
    print(f"{args.steps} steps of batch {args.batch_size} on {args.data} ({frames} train frames)")
    print("layout                              tokens/s  ratio")
    baseline = None
    with tempfile.TemporaryDirectory() as scratch:
        layouts = [
            ("1 process, default threads", [], args.batch_size, None),
            ("1 process, 1 thread", [], args.batch_size, 1),
            (
                f"{args.processes} processes x 1 thread (DDP)",
                ["torchrun", "--standalone", f"--nproc_per_node={args.processes}", "--no-python"],
                args.batch_size // args.processes,
                1,
            ),
        ]
        for index, (label, launcher, per_process_batch, threads) in enumerate(layouts):
            run_dir = Path(scratch) / f"run-{index}"
            command = [
                *launcher,
                gptdriver,
                "train",
                "--data",
                str(args.data),
                "--out",
                str(run_dir),
                "--epochs",
                f"{epochs:.6f}",
                "--batch-size",
                str(per_process_batch),
                "--no-resume",
            ]
            if threads:
                command += ["--threads", str(threads)]
            rate = train_tokens_per_second(command, run_dir)
            baseline = baseline or rate
            print(f"{label:34s} {rate:9,.0f}  {rate / baseline:5.2f}")


if __name__ == "__main__":
    main()
