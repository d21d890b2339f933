"""Worker processes die with their parent, whatever signal ends it (issue 24: orphan workers)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")

SRC = str(Path(__file__).resolve().parents[1] / "src")


def descendants(pid: int) -> set[int]:
    """Every living descendant of ``pid`` (from /proc's parent links)."""
    parent_of = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent_of[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parent_of.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pids: set[int]) -> set[int]:
    living = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":  # a zombie is dead, waiting for init to reap it
            living.add(pid)
    return living


def wait_for(condition, timeout_s: float, step_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step_s)
    return condition()


def kill_and_check(process: subprocess.Popen, signum: int, expected_children: int, settle_s: float = 1.0) -> None:
    """Wait for the parent's workers (and ``settle_s`` more, so they are at work), kill the parent
    with ``signum``, and assert that none of its descendants outlives it by more than a few seconds."""
    children: set[int] = set()
    try:
        children = (
            wait_for(
                lambda: descendants(process.pid) if len(descendants(process.pid)) >= expected_children else None, 120
            )
            or set()
        )
        assert children and len(children) >= expected_children, f"the workers never started: {children}"
        time.sleep(settle_s)
        children = descendants(process.pid)
        os.kill(process.pid, signum)
        process.wait(timeout=30)
        survivors = wait_for(lambda: not alive(children), 10) or alive(children)
        assert survivors is True, f"orphans after {signal.Signals(signum).name}: {alive(children)}"
    finally:  # never leave a process behind, even when the test fails
        for pid in alive(children | descendants(process.pid)):
            os.kill(pid, signal.SIGKILL)
        process.kill()


POOL_SCRIPT = textwrap.dedent(
    """
    import time
    from gptdriver.workers import process_pool

    with process_pool(2) as pool:
        futures = [pool.submit(time.sleep, 120) for _ in range(2)]
        time.sleep(120)
    """
)


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_pool_workers_and_the_resource_tracker_die_with_a_killed_parent(signum):
    process = subprocess.Popen([sys.executable, "-c", POOL_SCRIPT], env={**os.environ, "PYTHONPATH": SRC})
    kill_and_check(process, signum, expected_children=3)  # two workers and the resource tracker


@pytest.mark.slow
def test_simulate_leaves_no_orphan_when_killed(tmp_path):
    gptdriver = [sys.executable, "-c", "from gptdriver.cli import entry_point; entry_point()"]
    process = subprocess.Popen(
        [*gptdriver, "simulate", "--scenes", "4", "--workers", "2", "--duration", "20", "--out", str(tmp_path / "sim")],
        env={**os.environ, "PYTHONPATH": SRC},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    kill_and_check(process, signal.SIGKILL, expected_children=3, settle_s=8.0)  # mid-scene
