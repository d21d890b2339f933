"""``simulate`` resumes scene by scene after a kill, and stale partial outputs are swept (issue 24)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.partials import sweep_stale_partials
from gptdriver.sources.highway import simulate as simulate_module
from gptdriver.sources.highway.config import SimulationConfig
from gptdriver.sources.highway.simulate import SceneResult, simulate_dataset
from gptdriver.testing import make_frame

SRC = str(Path(__file__).resolve().parents[1] / "src")


class ScriptedScenes:
    """Stands in for the simulator: scene i gives i + 1 frames; raises KeyboardInterrupt (a kill)
    when it reaches scene ``kill_at``."""

    def __init__(self, kill_at: int | None = None):
        self.kill_at = kill_at
        self.simulated: list[int] = []

    def __call__(self, config, scene, destination=None):
        if scene == self.kill_at:
            raise KeyboardInterrupt
        self.simulated.append(scene)
        frames = [
            make_frame(
                token=f"{config.env}-{config.seed}-{scene}-{i}", scene_id=f"scene-{scene}", speed=3.0 + scene + i
            )
            for i in range(scene + 1)
        ]
        return SceneResult(
            scene,
            frames,
            samples=10,
            ended="duration",
            route=None,
            ego_crashed=scene == 1,
            ego_lane_changes=scene,
            ego_hard_brakes=0,
        )


def _simulate(monkeypatch, out, scenes, seed=0, kill_at=None):
    scripted = ScriptedScenes(kill_at)
    monkeypatch.setattr(simulate_module, "simulate_scene", scripted)
    summary = simulate_dataset(
        SimulationConfig(env="highway", scenes=scenes, seed=seed), out, workers=1, show_progress=False
    )
    return scripted, summary


@pytest.mark.parametrize("kill_at", range(5))
def test_a_killed_simulate_resumes_scene_by_scene_and_writes_what_an_uninterrupted_run_writes(
    tmp_path, monkeypatch, kill_at
):
    _, full_summary = _simulate(monkeypatch, tmp_path / "full", scenes=5)

    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        _simulate(monkeypatch, out, scenes=5, kill_at=kill_at)
    assert not out.exists() and (tmp_path / ".resumed.scenes").is_dir()
    scripted, summary = _simulate(monkeypatch, out, scenes=5)
    assert scripted.simulated == list(range(kill_at, 5))  # the scenes before were kept, none redone
    assert summary == full_summary
    full, resumed = pq.read_table(tmp_path / "full" / "frames.parquet"), pq.read_table(out / "frames.parquet")
    assert resumed.equals(full)  # 0 lost, 0 duplicated, same order
    assert load_dataset(out).splits == load_dataset(tmp_path / "full").splits
    assert not (tmp_path / ".resumed.scenes").exists()  # removed once the dataset is written


def test_a_rerun_with_more_scenes_keeps_the_ones_done_and_other_settings_start_over(tmp_path, monkeypatch):
    out = tmp_path / "d"
    with pytest.raises(KeyboardInterrupt):
        _simulate(monkeypatch, out, scenes=3, kill_at=2)
    scripted, summary = _simulate(monkeypatch, out, scenes=4)
    assert scripted.simulated == [2, 3] and summary["scenes"] == 4

    other = tmp_path / "e"
    with pytest.raises(KeyboardInterrupt):
        _simulate(monkeypatch, other, scenes=3, kill_at=2)
    scripted, _ = _simulate(monkeypatch, other, scenes=3, seed=7)  # another seed: other scenes
    assert scripted.simulated == [0, 1, 2]
    assert all(frame.token.startswith("highway-7-") for frame in load_dataset(other).frames)


def test_a_damaged_stored_scene_is_simulated_again(tmp_path, monkeypatch):
    out = tmp_path / "d"
    with pytest.raises(KeyboardInterrupt):
        _simulate(monkeypatch, out, scenes=3, kill_at=2)
    (tmp_path / ".d.scenes" / "scene-0001.parquet").write_bytes(b"torn")
    scripted, _ = _simulate(monkeypatch, out, scenes=3)
    assert scripted.simulated == [1, 2]
    assert len(load_dataset(out).frames) == 1 + 2 + 3


def test_stale_partial_outputs_are_swept_and_a_live_writers_are_kept(tmp_path):
    out = tmp_path / "simw"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale_dir = tmp_path / f".simw.partial-{dead.pid}-x1y2"
    stale_dir.mkdir()
    (stale_dir / "frames.parquet").write_bytes(b"half")
    stale_old = tmp_path / f".simw.old-{dead.pid}"
    stale_old.mkdir()
    legacy = tmp_path / ".simw.partial-k3j4"  # written before partials named their process
    legacy.mkdir()
    live = tmp_path / f".simw.partial-{os.getpid()}-live"
    live.mkdir()
    unrelated = tmp_path / ".other.partial-1-x"
    unrelated.mkdir()
    write_dataset(out, [make_frame()], source="test")
    assert not stale_dir.exists() and not stale_old.exists() and not legacy.exists()
    assert live.exists() and unrelated.exists() and (out / "manifest.json").exists()
    assert sweep_stale_partials(out) == []


@pytest.mark.slow
def test_simulate_killed_with_sigkill_resumes_to_the_uninterrupted_dataset(tmp_path):
    gptdriver = [sys.executable, "-c", "from gptdriver.cli import entry_point; entry_point()"]
    args = ["simulate", "--scenes", "3", "--duration", "8", "--vehicles", "10", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": SRC}
    assert (
        subprocess.run([*gptdriver, *args, "--out", str(tmp_path / "full")], env=env, capture_output=True).returncode
        == 0
    )

    out = tmp_path / "killed"
    process = subprocess.Popen(
        [*gptdriver, *args, "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    store = tmp_path / ".killed.scenes"
    deadline = time.monotonic() + 300
    while not list(store.glob("scene-*.json")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    kept = len(list(store.glob("scene-*.json")))
    assert 1 <= kept < 3, kept
    rerun = subprocess.run([*gptdriver, *args, "--out", str(out)], env=env, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert pq.read_table(out / "frames.parquet").equals(pq.read_table(tmp_path / "full" / "frames.parquet"))
    tokens = [frame.token for frame in load_dataset(out).frames]
    assert len(tokens) == len(set(tokens)) and not store.exists()
    assert np.array_equal(
        [f.truth.future for f in load_dataset(out).frames],
        [f.truth.future for f in load_dataset(tmp_path / "full").frames],
    )


def test_stale_partials_inside_a_run_folder_are_swept(tmp_path):
    from gptdriver.partials import sweep_stale_partials_in

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    nested = tmp_path / "runs" / "fraction-0.1"
    nested.mkdir(parents=True)
    stale_folder = tmp_path / "runs" / f".fraction-0.5.partial-{dead.pid}-x1"
    (stale_folder / "model").mkdir(parents=True)
    (stale_folder / "model" / f".weights.partial-{dead.pid}").write_text("{}")
    stale = [
        tmp_path / f".config.json.partial-{dead.pid}",
        tmp_path / f".episode-0001.json.partial-{dead.pid}-k2j3",
        nested / f".metrics.json.partial-{dead.pid}",
    ]
    kept = [
        tmp_path / f".metrics.json.partial-{os.getpid()}",
        tmp_path / "config.json",
        tmp_path / ".model.partial",
        nested / "config.json",
    ]
    for path in stale + kept:
        path.write_text("{}")
    assert sorted(sweep_stale_partials_in(tmp_path)) == sorted(
        stale + [stale_folder]
    )  # nothing inside a removed folder
    assert all(path.exists() for path in kept) and not any(path.exists() for path in stale + [stale_folder])
    assert sweep_stale_partials_in(tmp_path / "missing") == []
