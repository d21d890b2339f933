"""Peak memory of a whole ``plan`` command, as it is and with what lowered it undone.

Each arm runs ``gptdriver plan --sample N --workers 1`` (default decoding) on the same even spread
of a dataset's val split in a child process of its own, and reads that child's peak resident set
from the kernel (``wait4``). The arms:

* ``now``: the code as it is. Only the planned rows are decoded, pandas is never imported, and
  oneDNN's primitive cache is capped at 8.
* ``uncapped``: the same with oneDNN's default cache of 1,024 primitives.
* ``before``: uncapped, and the dataset read as it was: pandas imported (pyarrow's conversions
  did) and the whole split read, the planned frames kept (views into the split's arrays).

It prints each arm's peak RSS, plans/s and avg L2, whether the answers are the same text, and the
ratios to ``before``; the arms alternate for ``--rounds`` rounds.

    .venv/bin/python benchmarks/bench_plan_memory.py --data DATA --frames 640
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from planning_setup import add_whole_plan_options

# The child: the CLI, with the dataset's reads put back the way they were for the arm "split".
_CHILD = """
import sys
if sys.argv.pop(1) == "before":
    import pandas  # noqa: F401
    from gptdriver.dataset.store import FRAMES_FILE, Dataset, read_frames

    def read_the_whole_split(self, rows):
        wanted = sorted(set(rows))
        split = sorted({r for name in self.splits for r in self.rows(name) if set(self.rows(name)) & set(wanted)})
        by_row = dict(zip(split, read_frames(self.path / FRAMES_FILE, split)))
        return [by_row[r] for r in wanted]

    Dataset.read = read_the_whole_split
from gptdriver.cli import entry_point
sys.argv[0] = "gptdriver"
entry_point()
"""
# Each arm's environment: the cache's capacity is read when oneDNN makes its first primitive.
ARMS = {"now": {}, "uncapped": {"ONEDNN_PRIMITIVE_CACHE_CAPACITY": "1024"}}
ARMS["before"] = ARMS["uncapped"]


def run_arm(arm: str, command: list[str]) -> tuple[float, float]:
    """(peak RSS in MiB, wall seconds) of one child running ``gptdriver`` ``command``."""
    started = time.perf_counter()
    environment = {**os.environ, **ARMS[arm]}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, arm, *command], stdout=subprocess.DEVNULL, env=environment)
    _, status, usage = os.wait4(child.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{arm}: gptdriver {' '.join(command)} exited with {os.waitstatus_to_exitcode(status)}")
    return usage.ru_maxrss / 1024, time.perf_counter() - started  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_whole_plan_options(parser, frames=640)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()

    from gptdriver.dataset import even_spread, load_dataset
    from gptdriver.dataset.predictions import read_predictions
    from gptdriver.evaluation.evaluate import evaluate_plans

    dataset = load_dataset(args.data)
    frames = dataset.read(even_spread(dataset.rows("val"), args.frames))
    print(
        f"whole `plan` commands, {len(frames)} of {len(dataset.rows('val'))} val frames of {args.data}, "
        f"{args.run}, dtype {args.dtype}, 1 worker"
    )
    peaks: dict[str, list[float]] = {arm: [] for arm in ARMS}
    plans: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(args.rounds):
            for arm in ARMS:
                out = Path(scratch) / f"{arm}-{round_}.jsonl"
                command = ["plan", "--model", args.run, "--data", str(args.data), "--sample", str(args.frames)]
                command += ["--workers", "1", "--dtype", args.dtype, "--out", str(out)]
                peak, seconds = run_arm(arm, command)
                plans[arm] = read_predictions(out)
                l2 = evaluate_plans(frames, plans[arm]).overall.l2["avg"]
                peaks[arm].append(peak)
                print(
                    f"round {round_ + 1}, {arm:8s}: peak RSS {peak:7.0f} MiB, "
                    f"{len(frames) / seconds:5.1f} plans/s (wall, start included), avg L2 {l2:.3f} m"
                )
    best = {arm: min(values) for arm, values in peaks.items()}
    for arm in ARMS:
        same = sum(plans[arm][t].text == plans["before"][t].text for t in plans["before"])
        print(
            f"{arm:8s}: lowest peak {best[arm]:5.0f} MiB, {best[arm] / best['before']:.2f}x before's; "
            f"the same answer text as before's on {same} of {len(frames)} frames (target: 1 GiB = 1024 MiB)"
        )


if __name__ == "__main__":
    main()
