"""The learned baselines (ego-mlp, object-mlp): learning, determinism, saving and loading."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from gptdriver.errors import GptDriverError
from gptdriver.frames.types import STEP_SECONDS
from gptdriver.planners.base import Planner
from gptdriver.planners.baselines import ConstantVelocityPlanner
from gptdriver.planners.mlp import EgoMLPPlanner, ObjectMLPPlanner, held_out_mask, seeded_torch
from gptdriver.planners.registry import load_planner
from gptdriver.testing import make_frame

TIMES = STEP_SECONDS * np.arange(1, 7)
SMALL = {"hidden_sizes": (64, 64), "max_epochs": 150, "patience": 15}
LATERAL = {"LEFT": -0.6, "RIGHT": 0.6, "FORWARD": 0.0}  # x = c t^2: 5.4 m at 3 s, a turn command


def turning_frames(count: int, seed: int, constant_speed: bool = False) -> list:
    """Egos at 2-15 m/s, accelerating or not, whose future bends the way the command says."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(count):
        speed = rng.uniform(2.0, 15.0)
        acceleration = 0.0 if constant_speed else rng.uniform(-1.0, 1.5)
        command = str(rng.choice(list(LATERAL)))
        future = np.column_stack([LATERAL[command] * TIMES**2, speed * TIMES + 0.5 * acceleration * TIMES**2])
        frames.append(
            make_frame(
                token=f"{seed}-{i}",
                scene_id=f"{seed}-scene-{i // 4}",
                speed=speed,
                acceleration=acceleration,
                future=future,
                command=command,
            )
        )
    return frames


def lead_vehicle_frames(count: int, seed: int) -> list:
    """Constant-speed egos; a stopped car in the ego's lane makes it brake to a stop, one in the
    next lane does not. The ego's own state is the same either way: only the objects tell."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(count):
        speed, distance = rng.uniform(6.0, 12.0), rng.uniform(18.0, 30.0)
        in_lane = i % 2 == 0
        if in_lane:
            deceleration = speed**2 / (2 * (distance - 10.0))
            stop_time = speed / deceleration
            t = np.minimum(TIMES, stop_time)
            forward = speed * t - 0.5 * deceleration * t**2
        else:
            forward = speed * TIMES
        frames.append(
            make_frame(
                token=f"{seed}-{i}",
                scene_id=f"{seed}-scene-{i // 4}",
                speed=speed,
                future=np.column_stack([np.zeros(6), forward]),
                command="FORWARD",
                objects=[{"xy": (0.0 if in_lane else 3.5, distance)}, {"xy": (-3.5, rng.uniform(-20, 40))}],
            )
        )
    return frames


def trajectories(planner: Planner, frames) -> np.ndarray:
    return np.array([p.trajectory for p in planner.plan(Planner.observations(frames))])


def mean_l2(planned: np.ndarray, frames) -> float:
    return float(np.linalg.norm(planned - np.array([f.truth.future for f in frames]), axis=-1).mean())


@pytest.fixture(scope="module")
def turning():
    return turning_frames(320, seed=1), turning_frames(80, seed=2)


@pytest.fixture(scope="module")
def ego_mlp(turning):
    return EgoMLPPlanner(seed=3, **SMALL).fit(turning[0])


# -- learning ------------------------------------------------------------------------------------


def test_ego_mlp_learns_speed_acceleration_and_command(turning, ego_mlp):
    train, test = turning
    learned = mean_l2(trajectories(ego_mlp, test), test)
    constant_velocity = mean_l2(trajectories(ConstantVelocityPlanner(), test), test)
    # What a network without any training signal can do at best: the mean training future.
    mean_future = mean_l2(np.broadcast_to(np.mean([f.truth.future for f in train], axis=0), (len(test), 6, 2)), test)
    assert learned < 0.3
    assert learned < 0.15 * constant_velocity  # CV knows neither the command nor the acceleration
    assert learned < 0.03 * mean_future
    summary = ego_mlp.training
    assert summary.train_frames + summary.held_out_frames == len(train)
    assert 0 < summary.held_out_frames < len(train) // 2
    assert 1 <= summary.best_epoch <= summary.epochs <= SMALL["max_epochs"]
    assert summary.held_out_l2_m < 0.3 and summary.seconds > 0


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_ego_mlp_matches_constant_velocity_on_constant_speed_driving(loss):
    train = [f for f in turning_frames(240, seed=4, constant_speed=True) if f.command.value == "FORWARD"]
    test = [f for f in turning_frames(90, seed=5, constant_speed=True) if f.command.value == "FORWARD"]
    planner = EgoMLPPlanner(seed=0, loss=loss, **SMALL).fit(train)
    gap = np.linalg.norm(trajectories(planner, test) - trajectories(ConstantVelocityPlanner(), test), axis=-1)
    assert gap.mean() < 0.25 and gap.max() < 1.5  # metres over 3 s at up to 15 m/s (45 m)


def test_object_mlp_uses_the_objects_that_ego_mlp_cannot_see():
    train, test = lead_vehicle_frames(320, seed=6), lead_vehicle_frames(80, seed=7)
    with_objects = ObjectMLPPlanner(seed=0, num_objects=4, **SMALL).fit(train)
    ego_only = EgoMLPPlanner(seed=0, **SMALL).fit(train)
    object_error, ego_error = (
        mean_l2(trajectories(with_objects, test), test),
        mean_l2(trajectories(ego_only, test), test),
    )
    assert ego_error > 1.0  # braking or not is a coin toss from the ego state alone
    assert object_error < 0.4 * ego_error


def test_object_mlp_learns_the_objects_from_a_few_scenes():
    # 48 frames of 12 scenes: too few for a network with separate weights per object slot.
    train, test = lead_vehicle_frames(48, seed=8), lead_vehicle_frames(80, seed=9)
    with_objects = ObjectMLPPlanner(seed=0, **SMALL).fit(train)
    ego_only = EgoMLPPlanner(seed=0, **SMALL).fit(train)
    object_error, ego_error = (
        mean_l2(trajectories(with_objects, test), test),
        mean_l2(trajectories(ego_only, test), test),
    )
    assert object_error < 0.1 * ego_error  # a braking ego or not, told apart from 12 scenes


def test_object_mlp_reads_its_objects_as_a_set():
    from gptdriver.planners.features import EGO_FEATURES, OBJECT_FEATURES
    from gptdriver.planners.mlp import WaypointMLP

    with seeded_torch(0):
        network = WaypointMLP(EGO_FEATURES + 3 * OBJECT_FEATURES, (32,), num_objects=3).eval()
    rows = torch.randn(3, OBJECT_FEATURES)
    rows[:, -1] = torch.tensor([1.0, 1.0, 0.0])  # two present objects, then padding
    ego = torch.randn(EGO_FEATURES)

    def plan(*object_rows):
        return network(torch.cat([ego, *object_rows])[None])

    reference = plan(rows[0], rows[1], rows[2])
    torch.testing.assert_close(plan(rows[1], rows[0], rows[2]), reference)  # order does not matter
    torch.testing.assert_close(plan(rows[0], rows[1], torch.zeros(OBJECT_FEATURES)), reference)  # padding is ignored
    third = rows[2].clone()
    third[-1] = 1.0
    assert not torch.allclose(plan(rows[0], rows[1], third), reference)  # a present object counts
    with pytest.raises(ValueError, match="does not hold"):
        WaypointMLP(EGO_FEATURES + 5, (32,), num_objects=1)


def test_planning_never_depends_on_the_ground_truth(turning, ego_mlp):
    frame = turning[1][0]
    changed = dataclasses.replace(frame, truth=dataclasses.replace(frame.truth, future=frame.truth.future * 0 + 7.0))
    observations = [frame.observation, changed.observation]
    assert not hasattr(observations[0], "truth")
    first, second = ego_mlp.plan(observations)
    np.testing.assert_array_equal(first.trajectory, second.trajectory)
    assert first.token == frame.token and first.trajectory.shape == (6, 2) and first.latency_s >= 0


# -- determinism ---------------------------------------------------------------------------------


def test_same_seed_same_weights_and_plans_other_seed_differs(turning, ego_mlp):
    train, test = turning
    settings = {**SMALL, "max_epochs": 5}
    first, second = EgoMLPPlanner(seed=11, **settings).fit(train), EgoMLPPlanner(seed=11, **settings).fit(train)
    other = EgoMLPPlanner(seed=12, **settings).fit(train)
    for key, value in first.network.state_dict().items():
        assert torch.equal(value, second.network.state_dict()[key]), key
    np.testing.assert_array_equal(trajectories(first, test), trajectories(second, test))
    assert not torch.equal(first.network.layers[0].weight, other.network.layers[0].weight)


def test_training_leaves_the_callers_torch_state_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    threads = torch.get_num_threads()
    with seeded_torch(0):
        torch.rand(10)
        assert torch.are_deterministic_algorithms_enabled() and torch.get_num_threads() == 1
    assert torch.equal(torch.rand(3), expected)
    assert not torch.are_deterministic_algorithms_enabled()
    assert torch.get_num_threads() == threads


def test_held_out_frames_are_whole_scenes_or_single_frames_of_one_scene():
    frames = turning_frames(40, seed=8)
    held = held_out_mask(frames, 0.25, seed=0)
    held_scenes = {f.scene_id for f, h in zip(frames, held) if h}
    kept_scenes = {f.scene_id for f, h in zip(frames, held) if not h}
    assert held_scenes and kept_scenes and not held_scenes & kept_scenes
    one_scene = [dataclasses.replace(f, observation=dataclasses.replace(f.observation, scene_id="s")) for f in frames]
    assert held_out_mask(one_scene, 0.25, seed=0).sum() == 10


# -- saving and loading --------------------------------------------------------------------------


def test_save_and_load_round_trip_gives_identical_plans(tmp_path, turning, ego_mlp):
    test = turning[1]
    directory = ego_mlp.save_pretrained(tmp_path / "ego")
    assert {p.name for p in directory.iterdir()} == {"config.json", "model.safetensors"}
    config = json.loads((directory / "config.json").read_text())
    assert config["planner"] == "ego-mlp" and config["config"]["seed"] == 3
    for loaded in (EgoMLPPlanner.from_pretrained(directory), load_planner(directory)):
        assert isinstance(loaded, EgoMLPPlanner)
        np.testing.assert_array_equal(trajectories(loaded, test), trajectories(ego_mlp, test))
        assert loaded.training == ego_mlp.training and loaded.config == ego_mlp.config


def test_object_mlp_with_dropout_round_trip(tmp_path):
    frames = lead_vehicle_frames(24, seed=9)
    planner = ObjectMLPPlanner(seed=0, num_objects=3, hidden_sizes=(16,), dropout=0.5, max_epochs=3).fit(frames)
    # Dropout is for training only: planning twice gives the same answer.
    np.testing.assert_array_equal(trajectories(planner, frames), trajectories(planner, frames))
    loaded = load_planner(planner.save_pretrained(tmp_path / "obj"))
    assert isinstance(loaded, ObjectMLPPlanner) and loaded.config == planner.config
    np.testing.assert_array_equal(trajectories(loaded, frames), trajectories(planner, frames))


@pytest.fixture()
def saved(tmp_path, ego_mlp):
    return ego_mlp.save_pretrained(tmp_path / "saved")


def edit_config(directory, **changes):
    config = json.loads((directory / "config.json").read_text())
    for key, value in changes.items():
        target = config
        *parents, leaf = key.split(".")
        for parent in parents:
            target = target[parent]
        target[leaf] = value
    (directory / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "model.safetensors").unlink(), "no model.safetensors"),
        (lambda d: (d / "model.safetensors").write_bytes(b"\x00garbage" * 10), "corrupt safetensors"),
        (lambda d: (d / "config.json").write_text("[1, 2"), "not valid JSON"),
        (lambda d: edit_config(d, **{"config.hidden_sizes": [32]}), "weights do not match"),
        (lambda d: edit_config(d, **{"config.loss": "l3"}), "loss"),
        (lambda d: edit_config(d, format_version=99), "format version 99"),
        (lambda d: edit_config(d, planner="object-mlp"), "object-mlp"),
        (lambda d: edit_config(d, input_dim=3), "input_dim 3"),
        (lambda d: edit_config(d, training={"epochs": "many"}), "training"),
    ],
)
def test_loading_a_damaged_directory_is_a_clear_error(saved, damage, message):
    damage(saved)
    with pytest.raises(GptDriverError, match=message):
        EgoMLPPlanner.from_pretrained(saved)


def test_loading_a_missing_directory_or_the_wrong_kind_is_a_clear_error(tmp_path, saved):
    with pytest.raises(GptDriverError, match="no such model directory"):
        EgoMLPPlanner.from_pretrained(tmp_path / "absent")
    with pytest.raises(GptDriverError, match="holds a 'ego-mlp' planner, not 'object-mlp'"):
        ObjectMLPPlanner.from_pretrained(saved)


# -- misuse --------------------------------------------------------------------------------------


def test_untrained_planner_and_too_few_frames_are_clear_errors():
    planner = EgoMLPPlanner()
    with pytest.raises(GptDriverError, match="not trained"):
        planner.plan([make_frame().observation])
    with pytest.raises(GptDriverError, match="not trained"):
        planner.save_pretrained("/nonexistent/never-written")
    no_future = make_frame(token="b")
    no_future = dataclasses.replace(
        no_future, truth=dataclasses.replace(no_future.truth, future_mask=np.zeros(6, bool))
    )
    with pytest.raises(GptDriverError, match="at least 2 training frames.*got 1"):
        planner.fit([make_frame(token="a"), no_future])


def curving_road_frames(count: int, seed: int) -> list:
    """Egos driving straight so far, on roads that curve ahead by a random amount either way; the
    human future follows the lane. Only the map tells the curve (the command is FORWARD)."""
    from gptdriver.frames.roadmap import Lane, RoadMap, route_rollout

    rng = np.random.default_rng(seed)
    frames = []
    for i in range(count):
        speed, bend = rng.uniform(5.0, 12.0), rng.uniform(-0.02, 0.02)
        y = np.linspace(-20.0, 80.0, 60)
        lane = Lane("lane", np.column_stack([bend * np.maximum(y, 0.0) ** 2, y]), 3.5)
        road_map = RoadMap(lanes=(lane,), route=("lane",))
        future = route_rollout(road_map, speed, TIMES)
        frames.append(
            make_frame(
                token=f"{seed}-{i}",
                scene_id=f"{seed}-scene-{i // 4}",
                speed=speed,
                future=future,
                command="FORWARD",
                road_map=road_map,
                objects=[{"xy": (-3.5, rng.uniform(-20, 40))}],
            )
        )
    return frames


def test_context_mlp_follows_the_road_that_object_mlp_cannot_see(tmp_path):
    from gptdriver.planners.mlp import ContextMLPPlanner

    train, test = curving_road_frames(240, seed=0), curving_road_frames(40, seed=1)
    context = ContextMLPPlanner(seed=0, **SMALL).fit(train)
    objects = ObjectMLPPlanner(seed=0, **SMALL).fit(train)
    context_l2, object_l2 = mean_l2(trajectories(context, test), test), mean_l2(trajectories(objects, test), test)
    assert context_l2 < 0.5 * object_l2, (context_l2, object_l2)
    # It saves and loads like the other MLPs, and the loaded one plans the same.
    loaded = load_planner(context.save_pretrained(tmp_path / "context"))
    assert loaded.name == "context-mlp" and loaded.config.route
    np.testing.assert_allclose(trajectories(loaded, test), trajectories(context, test), atol=1e-6)
    # Without a map it still plans, reading the route as absent.
    bare = [make_frame(token="bare", speed=8.0)]
    assert np.all(np.isfinite(trajectories(context, bare)))


def test_only_context_mlp_reads_the_route():
    from gptdriver.planners.mlp import ContextMLPPlanner

    with pytest.raises(GptDriverError, match="reads no map"):
        EgoMLPPlanner(route=True)
    with pytest.raises(GptDriverError, match="reads no map"):
        ObjectMLPPlanner(route=True)
    with pytest.raises(GptDriverError, match="route must be true"):
        ContextMLPPlanner(route=False)
