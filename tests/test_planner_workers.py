"""Planning in worker processes: the same plans in the same order, workers that die with their
parent, and local decoding on one thread for small models."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from functools import partial
from types import SimpleNamespace

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset.predictions import read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.planners.base import Planner
from gptdriver.planners.registry import make_planner
from gptdriver.planners.workers import BATCHES_PER_WORKER_ROUND, FRAMES_PER_WORKER, PlannerPool, default_workers
from lm_support import TINY_MODEL, corpus, decoding_config, varied_frames, write_varied_dataset


@pytest.mark.slow  # starts planning processes
def test_a_pool_plans_what_one_planner_plans_in_the_same_order():
    observations = [frame.observation for frame in varied_frames(7, seed=2)]
    expected = make_planner("constant-velocity").plan(observations)
    with PlannerPool(partial(make_planner, "constant-velocity"), workers=3) as pool:
        plans = pool.plan(observations)
        assert pool.plan([]) == []
    assert [p.token for p in plans] == [o.token for o in observations]
    for plan, reference in zip(plans, expected):
        assert np.array_equal(plan.trajectory, reference.trajectory)


@dataclass
class _Counts:
    """Decoding counters as a language-model backend keeps them: summed with ``add``."""

    frames: int = 0

    def add(self, other: _Counts) -> None:
        self.frames += other.frames


class _CountingPlanner(Planner):
    """Constant velocity, with a backend that counts the frames it planned, and the tokens it planned."""

    name = "counting"

    def __init__(self):
        self.backend = SimpleNamespace(stats=_Counts())
        self.planned: list[str] = []
        self._planner = make_planner("constant-velocity")

    def plan(self, observations):
        self.backend.stats.frames += len(observations)
        self.planned += [o.token for o in observations]
        return self._planner.plan(observations)


@pytest.mark.slow  # starts planning processes
def test_a_pool_with_this_process_planner_plans_the_last_shard_here():
    """Three workers, one of them this process: the same plans in order, the last shard planned
    here, and the counters of all three summed."""
    observations = [frame.observation for frame in varied_frames(7, seed=2)]
    expected = make_planner("constant-velocity").plan(observations)
    local = _CountingPlanner()
    with PlannerPool(_CountingPlanner, workers=3, local=local) as pool:
        plans = pool.plan(observations)
        assert pool.stats.frames == 7
    assert local.planned == [o.token for o in observations[6:]]  # shards of 3, 3 and 1
    assert [p.token for p in plans] == [o.token for o in observations]
    for plan, reference in zip(plans, expected):
        assert np.array_equal(plan.trajectory, reference.trajectory)


@pytest.mark.slow  # starts planning processes
def test_chunks_go_to_whoever_is_free_workers_from_the_front_this_process_from_the_back():
    """Chunks of two: the plans in order whoever planned which, this process's from the back
    (the last chunk first), and every frame counted once."""
    observations = [frame.observation for frame in varied_frames(7, seed=2)]
    tokens = [o.token for o in observations]
    local = _CountingPlanner()
    with PlannerPool(_CountingPlanner, workers=2, local=local, chunk=2) as pool:
        plans = pool.plan(observations)
        assert pool.stats.frames == 7
    assert [p.token for p in plans] == tokens
    assert local.planned[:1] == tokens[6:]  # the last chunk, first
    chunks_here = [tokens[i : i + 2] for i in range(0, 7, 2)][::-1][: -(-len(local.planned) // 2)]
    assert local.planned == [token for chunk in chunks_here for token in chunk]


def test_one_worker_that_is_this_process_starts_no_process():
    """With one worker and this process's planner, nothing is started: a loader that cannot load
    is never called."""
    observations = [frame.observation for frame in varied_frames(3, seed=2)]
    local = _CountingPlanner()
    with PlannerPool(_no_such_planner, workers=1, local=local) as pool:
        plans = pool.plan(observations)
    assert local.planned == [o.token for o in observations] and len(plans) == 3


def test_pool_settings_are_checked():
    with pytest.raises(GptDriverError, match="workers must be at least 1"):
        PlannerPool(partial(make_planner, "constant-velocity"), workers=0)
    with pytest.raises(GptDriverError, match="threads per worker"):
        PlannerPool(partial(make_planner, "constant-velocity"), workers=1, threads=0)
    with pytest.raises(GptDriverError, match="chunk must be at least 1"):
        PlannerPool(partial(make_planner, "constant-velocity"), workers=1, local=_CountingPlanner(), chunk=0)


def _no_such_planner():
    raise GptDriverError("cannot load")


@pytest.mark.slow  # starts planning processes
def test_a_worker_that_cannot_load_its_planner_is_a_one_line_error():
    with (
        PlannerPool(_no_such_planner, workers=1) as pool,
        pytest.raises(GptDriverError, match="rerun with --workers 1"),
    ):
        pool.plan([varied_frames(1)[0].observation])


def test_workers_are_one_per_core_with_enough_batches_and_one_on_a_gpu(monkeypatch):
    from gptdriver.planners import workers

    monkeypatch.setattr(workers, "available_cores", lambda: 2)
    assert default_workers("cpu", 2 * FRAMES_PER_WORKER) == 2
    assert default_workers("cpu", 10_000) == 2
    assert default_workers("cpu", 2 * FRAMES_PER_WORKER - 1) == 1  # too few frames to pay for a second worker's start
    assert default_workers("cuda", 10_000) == 1


@pytest.mark.slow  # starts planning processes
@pytest.mark.parametrize("signal_number", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_their_parent(signal_number, tmp_path):
    script = textwrap.dedent(
        """
        import sys, time
        from functools import partial
        from gptdriver.planners.registry import make_planner
        from gptdriver.planners.workers import PlannerPool
        from gptdriver.testing import make_frame

        pool = PlannerPool(partial(make_planner, "constant-velocity"), workers=2)
        pool.plan([make_frame(token=str(i)).observation for i in range(4)])
        print(" ".join(str(pid) for pid in pool._pool._processes), flush=True)
        time.sleep(600)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        children = [int(pid) for pid in parent.stdout.readline().split()]
        assert len(children) == 2 and all(_alive(pid) for pid in children)
        parent.send_signal(signal_number)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(pid) for pid in children)
    finally:
        parent.kill()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_varied_dataset(tmp_path_factory.mktemp("workers-data") / "data", count=24)


@pytest.fixture(scope="module")
def run_dir(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("workers-run") / "run"
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--out",
                str(out),
                "--from-scratch",
                "--size",
                "tiny",
                "--epochs",
                "1",
                "--batch-size",
                "8",
            ]
        )
        == 0
    )
    return out


@pytest.mark.slow
def test_plan_with_workers_writes_the_file_one_process_writes_and_resumes(run_dir, data, tmp_path, capsys, monkeypatch):
    rounds = []
    pool_plan = PlannerPool.plan
    monkeypatch.setattr(PlannerPool, "plan", lambda pool, obs: rounds.append(len(obs)) or pool_plan(pool, obs))
    one, two = tmp_path / "one.jsonl", tmp_path / "two.jsonl"
    # Two workers (one of them this process) plan rounds of several batches (BATCHES_PER_WORKER_ROUND),
    # each batch by whichever is free: the batches one process decodes, so the same answers in any dtype.
    common = ["plan", "--model", str(run_dir), "--data", str(data), "--batch-size", "2", "--max-new-tokens", "16"]
    assert main(common + ["--out", str(one), "--workers", "1"]) == 0
    assert main(common + ["--out", str(two), "--workers", "2", "--limit", "3"]) == 0
    assert main(common + ["--out", str(two), "--workers", "2"]) == 0
    assert "3 already in" in capsys.readouterr().out
    first, second = read_predictions(one), read_predictions(two)
    assert list(first) == list(second)
    assert [p.text for p in first.values()] == [p.text for p in second.values()]
    # A round gives both workers several batches of 2 (it waits for the slower): the 5 frames left are one round.
    assert BATCHES_PER_WORKER_ROUND > 1 and len(first) - 3 <= 2 * 2 * BATCHES_PER_WORKER_ROUND
    assert rounds == [3, len(first) - 3] and len(first) - 3 > 2 * 2


def test_workers_are_for_local_models(data, tmp_path, capsys):
    arguments = [
        "plan",
        "--model",
        "openai:gpt-4o-mini",
        "--data",
        str(data),
        "--out",
        str(tmp_path / "p.jsonl"),
        "--workers",
        "2",
    ]
    assert main(arguments) == 1
    err = capsys.readouterr().err
    assert "--workers is for local models" in err and "Traceback" not in err


@pytest.mark.slow  # starts planning processes
def test_small_models_decode_on_one_thread_and_leave_torch_as_it_was():
    import torch

    from gptdriver.language.chat import ChatPrompt
    from gptdriver.planners.lm.embedded import build_embedded_model
    from gptdriver.planners.lm.local_backend import LocalBackend
    from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer

    tokenizer = train_tokenizer(corpus(varied_frames(6)), TokenizerConfig(word_vocab_size=320))
    model = build_embedded_model(TINY_MODEL, tokenizer).eval()
    seen = []
    model.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        LocalBackend(model, tokenizer, decoding_config(max_new_tokens=4)).complete([ChatPrompt(system="s", user="u")])
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
        seen.clear()
        LocalBackend(model, tokenizer, decoding_config(max_new_tokens=4, threads=2)).complete(
            [ChatPrompt(system="s", user="u")]
        )
        assert set(seen) == {2}
        with pytest.raises(GptDriverError, match="threads must be at least 1"):
            LocalBackend(model, tokenizer, decoding_config(threads=0))
    finally:
        torch.set_num_threads(before)
