"""``gptdriver baseline``: train on one split, predict another, save and load, and user errors."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import predictions, write_dataset
from gptdriver.testing import make_frame


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """24 frames in 6 scenes; scenes 0-3 train, 4-5 val. Egos accelerate gently at various speeds."""
    frames = [
        make_frame(token=f"f{i}", scene_id=f"scene-{i // 4}", speed=3.0 + i * 0.4, acceleration=0.1 * (i % 3))
        for i in range(24)
    ]
    splits = {"train": [f"scene-{s}" for s in range(4)], "val": ["scene-4", "scene-5"]}
    path = write_dataset(tmp_path_factory.mktemp("data") / "tiny", frames, source="test", splits=splits)
    return path, {f.token: f for f in frames if f.scene_id in splits["val"]}


def run(capsys, *args) -> tuple[int, str, str]:
    code = main(["baseline", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_constant_velocity_predicts_the_val_split(tmp_path, capsys, dataset):
    data, val = dataset
    out = tmp_path / "cv.jsonl"
    code, stdout, _ = run(capsys, "constant-velocity", "--data", data, "--out", out)
    assert code == 0 and "wrote 8" in stdout
    plans = predictions.read_predictions(out)
    assert set(plans) == set(val)
    for token, plan in plans.items():
        speed = val[token].ego.velocity[1]
        np.testing.assert_allclose(plan.trajectory[:, 1], speed * 0.5 * np.arange(1, 7), atol=1e-6)


def test_ego_mlp_trains_saves_and_reloads_to_the_same_predictions(tmp_path, capsys, dataset):
    data, val = dataset
    model, first, second = tmp_path / "model", tmp_path / "first.jsonl", tmp_path / "second.jsonl"
    code, stdout, _ = run(
        capsys, "ego-mlp", "--data", data, "--out", first, "--save", model, "--epochs", "3", "--seed", "2"
    )
    assert code == 0, stdout
    assert "train loss" in stdout and "val loss" in stdout and "saved ego-mlp" in stdout
    assert (model / "config.json").exists() and (model / "model.safetensors").exists()
    code, stdout, _ = run(capsys, "ego-mlp", "--data", data, "--out", second, "--load", model)
    assert code == 0 and "train loss" not in stdout
    trained, loaded = predictions.read_predictions(first), predictions.read_predictions(second)
    assert set(trained) == set(loaded) == set(val)
    for token in val:
        np.testing.assert_allclose(loaded[token].trajectory, trained[token].trajectory, atol=1e-6)


def test_object_mlp_predicts_every_frame_with_split_all(tmp_path, capsys, dataset):
    data, _ = dataset
    out = tmp_path / "obj.jsonl"
    code, _, _ = run(capsys, "object-mlp", "--data", data, "--out", out, "--split", "all", "--epochs", "2")
    assert code == 0
    assert len(predictions.read_predictions(out)) == 24


@pytest.fixture(scope="module")
def empty_train(tmp_path_factory):
    frames = [make_frame(token=f"g{i}", scene_id=f"s{i}") for i in range(3)]
    splits = {"train": [], "val": ["s0", "s1", "s2"]}
    return write_dataset(tmp_path_factory.mktemp("data") / "no-train", frames, source="test", splits=splits)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["constant-jerk"], "unknown baseline 'constant-jerk'"),
        (["ego-mlp", "--data", "{tmp}/absent"], "no such dataset directory"),
        (["ego-mlp", "--data", "{empty_train}"], "training split 'train' is empty"),
        (["ego-mlp", "--split", "test"], "no split 'test'"),
        (["ego-mlp", "--train-split", "nope"], "no split 'nope'"),
        (["constant-velocity", "--save", "{tmp}/m"], "nothing to train, save or load"),
        (["ego-mlp", "--save", "{tmp}/m", "--load", "{tmp}/m"], "exclude each other"),
        (["ego-mlp", "--load", "{tmp}/absent-model"], "no such model directory"),
        (["ego-mlp", "--k", "3"], "--k is the memory baseline's; ego-mlp takes no K"),
        (["memory", "--data", "{empty_train}"], "training split 'train' is empty"),
    ],
)
def test_user_mistakes_are_one_line_errors(tmp_path, capsys, dataset, empty_train, args, message):
    data, _ = dataset
    args = [a.format(tmp=tmp_path, empty_train=empty_train) for a in args]
    if "--data" not in args:
        args += ["--data", str(data)]
    code, stdout, stderr = run(capsys, *args, "--out", tmp_path / "out.jsonl")
    assert code == 1
    assert message in stderr and "Traceback" not in stderr + stdout
    assert len(stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.jsonl").exists()


def test_loading_a_model_of_another_baseline_is_an_error(tmp_path, capsys, dataset):
    data, _ = dataset
    model = tmp_path / "obj"
    assert (
        run(capsys, "object-mlp", "--data", data, "--out", tmp_path / "a.jsonl", "--save", model, "--epochs", "1")[0]
        == 0
    )
    code, _, stderr = run(capsys, "ego-mlp", "--data", data, "--out", tmp_path / "b.jsonl", "--load", model)
    assert code == 1 and "holds a 'object-mlp' model, not 'ego-mlp'" in stderr


def test_memory_plans_with_the_nearest_train_future_saves_and_reloads(tmp_path, capsys, dataset):
    from gptdriver.dataset import load_dataset
    from gptdriver.planners.memory import ExperienceMemory

    data, val = dataset
    model, first, second, mean = (tmp_path / name for name in ("memory", "first.jsonl", "second.jsonl", "mean.jsonl"))
    code, stdout, _ = run(capsys, "memory", "--data", data, "--out", first, "--save", model)
    assert code == 0 and "saved memory" in stdout and "wrote 8 memory plans" in stdout
    assert (model / "memory.safetensors").exists() and (model / "memory.json").exists()
    train = load_dataset(data).split("train")
    memory = ExperienceMemory.build(train)
    recall = memory.retrieve([frame.observation for frame in val.values()], 2)
    planned = predictions.read_predictions(first)
    for frame, row in zip(val.values(), recall.indices):
        np.testing.assert_allclose(planned[frame.token].trajectory, train[row[0]].truth.future, atol=1e-6)
    code, _, _ = run(capsys, "memory", "--data", data, "--out", second, "--load", model)
    assert code == 0
    reloaded = predictions.read_predictions(second)
    for token in val:
        np.testing.assert_allclose(reloaded[token].trajectory, planned[token].trajectory, atol=1e-9)
    # --k averages the k nearest, with a saved memory too.
    code, _, _ = run(capsys, "memory", "--data", data, "--out", mean, "--load", model, "--k", "2")
    assert code == 0
    averaged = predictions.read_predictions(mean)
    for frame, row in zip(val.values(), recall.indices):
        np.testing.assert_allclose(
            averaged[frame.token].trajectory, np.mean([train[j].truth.future for j in row], axis=0), atol=1e-6
        )
