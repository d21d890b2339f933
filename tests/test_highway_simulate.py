"""The highway-env source on the real simulator: the human ego, real turns, density, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.dataset import load_dataset
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Command
from gptdriver.reports.dataset_info import neighbour_counts
from gptdriver.sources.highway.config import SimulationConfig
from gptdriver.sources.highway.simulate import scene_seed, simulate_dataset, simulate_scene


def _config(env: str, **overrides) -> SimulationConfig:
    return SimulationConfig(env=env, scenes=1, **overrides).resolved()


def test_the_ego_is_an_idm_driver_in_control():
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import MDPVehicle

    from gptdriver.sources.highway.ego import build_scene

    env, ego, route = build_scene(_config("highway", vehicles_count=10), scene_seed(0, 0))
    assert isinstance(ego, IDMVehicle) and env.vehicle is ego and ego in env.road.vehicles
    assert not any(isinstance(v, MDPVehicle) for v in env.road.vehicles) and route is None
    # The highway ego starts inside the traffic, not behind it.
    assert any(v.position[0] < ego.position[0] for v in env.road.vehicles if v is not ego)


@pytest.mark.parametrize("destination, turn, sign", [("o1", Command.LEFT, -1), ("o3", Command.RIGHT, +1)])
def test_real_intersection_turns_have_the_right_sign(destination, turn, sign):
    config = _config("intersection", vehicles_count=2, vehicles_density=0.1, duration=30.0)
    result = simulate_scene(config, 0, destination=destination)
    commands = [frame.command for frame in result.frames]
    assert turn in commands and ({Command.LEFT, Command.RIGHT} - {turn}).isdisjoint(commands)
    for frame in result.frames:
        if frame.command is turn:
            assert sign * frame.truth.future[-1, 0] >= 2.0  # left: x <= -2 m, right: x >= 2 m
    # The ego's heading turns counter-clockwise for a left turn (positive yaw rate).
    assert sign * sum(frame.ego.yaw_rate for frame in result.frames) < -1.0
    # The clip stops at the end of the exit road instead of running off the map.
    assert result.ended == "left the map" and result.samples < 61
    assert result.route == {"o1": "left", "o3": "right"}[destination]


def test_an_unknown_exit_is_refused():
    from gptdriver.sources.highway.ego import build_scene

    with pytest.raises(GptDriverError, match="no exit 'o9'"):
        build_scene(_config("intersection"), 0, destination="o9")


@pytest.mark.slow
def test_default_highway_traffic_is_dense():
    result = simulate_scene(_config("highway", duration=8.0), 1)
    assert len(result.frames) == 2 * 8 - 9
    assert neighbour_counts(result.frames).mean() >= 2.5
    frame = result.frames[0]
    assert frame.ego.velocity[1] > 10 and abs(frame.ego.velocity[0]) < 1e-6
    assert np.all(np.diff(frame.ego.history[:, 1]) > 0)  # it came from behind
    assert np.all(np.hypot(frame.objects.boxes[:, 0], frame.objects.boxes[:, 1]) <= 50.0)
    assert set(frame.source.split(":")) == {"highway-env", "highway"}


@pytest.mark.slow
def test_same_arguments_give_the_same_bytes_whatever_the_workers(tmp_path):
    config = SimulationConfig(env="merge", scenes=2, seed=5, vehicles_count=8, duration=6.0)
    one = simulate_dataset(config, tmp_path / "one", workers=1, show_progress=False)
    again = simulate_dataset(config, tmp_path / "again", workers=1, show_progress=False)
    two = simulate_dataset(config, tmp_path / "two", workers=2, show_progress=False)
    frames = (tmp_path / "one" / "frames.parquet").read_bytes()
    assert (
        frames
        == (tmp_path / "again" / "frames.parquet").read_bytes()
        == (tmp_path / "two" / "frames.parquet").read_bytes()
    )
    assert one == again == two and one["frames"] == 2 * (2 * 6 - 9)

    dataset = load_dataset(tmp_path / "one")
    tokens = [frame.token for frame in dataset.frames]
    assert tokens[0] == "merge-s5-0000-t004" and len(set(tokens)) == len(tokens)
    assert dataset.manifest["source"] == "highway-env:merge" and dataset.manifest["seed"] == 5
    assert dataset.manifest["config"]["vehicles_count"] == 8 and dataset.manifest["config"]["lanes"] == 3
    assert "ego_crashes" in dataset.manifest["counts"] and dataset.manifest["simulation"]["scenes"] == 2

    other_seed = simulate_dataset(
        SimulationConfig(env="merge", scenes=2, seed=6, vehicles_count=8, duration=6.0),
        tmp_path / "other",
        workers=1,
        show_progress=False,
    )
    assert other_seed["frames"] == one["frames"]
    assert (tmp_path / "other" / "frames.parquet").read_bytes() != frames
