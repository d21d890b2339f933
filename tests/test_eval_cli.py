"""``gptdriver evaluate``: JSON lines and GPT-Driver pickles in, metrics.json and tables out; user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.dataset.predictions import write_gptdriver_pickle, write_predictions
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.frames.plan import Plan
from gptdriver.testing import make_frame


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """12 frames in 4 scenes (3 in val), a parked car ahead in some of them."""
    frames = []
    for i in range(12):
        objects = (
            [{"xy": (0.0, 14.0 + i)}] if i % 2 else [{"category": "pedestrian", "xy": (2.0, 9.0), "size": (0.7, 0.7)}]
        )
        future = np.column_stack([np.linspace(-0.6, -3.6, 6) * (i % 3 == 0), 4.0 * 0.5 * np.arange(1, 7)])
        frames.append(make_frame(token=f"f{i}", scene_id=f"scene-{i // 3}", speed=4.0, future=future, objects=objects))
    splits = {"train": ["scene-0"], "val": ["scene-1", "scene-2", "scene-3"]}
    path = write_dataset(tmp_path_factory.mktemp("data") / "d", frames, source="test", splits=splits)
    val = [f for f in frames if f.scene_id != "scene-0"]
    plans = {f.token: Plan(f.token, np.column_stack([np.zeros(6), 2.5 * np.arange(1, 7)])) for f in val}
    plans["f4"] = Plan("f4", None, failure="parse error")
    return path, val, plans


def run(capsys, *args):
    code = main([*map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("convention", ["uniad", "stp3", "any"])
def test_evaluate_writes_metrics_json_matching_the_library(tmp_path, capsys, dataset, convention):
    data, val, plans = dataset
    pred = tmp_path / "plans.jsonl"
    write_predictions(pred, plans.values())
    out = tmp_path / "metrics.json"
    code, stdout, _ = run(capsys, "evaluate", "--data", data, "--pred", pred, "--convention", convention, "--out", out)
    assert code == 0, stdout
    metrics = json.loads(out.read_text())
    expected = evaluate_plans(val, plans, convention).to_dict()
    assert metrics["l2"] == pytest.approx(expected["l2"]) and metrics["collision"] == pytest.approx(
        expected["collision"]
    )
    assert metrics["collision"]["3s"] > 0  # the parked cars are hit
    assert (metrics["convention"], metrics["collision_method"], metrics["split"]) == (convention, "grid", "val")
    assert (metrics["frames"], metrics["invalid"], metrics["fallback"]) == (9, 1, "constant-velocity")
    assert set(metrics["valid_only"]) == {"frames", "l2", "collision"} and metrics["valid_only"]["frames"] == 8
    assert set(metrics["by_command"]) == {"FORWARD", "LEFT"} and metrics["by_meta_action"]
    assert "valid only" in stdout and "by mission command" in stdout and "1 of 9 plans invalid" in stdout


def test_evaluate_reads_gptdriver_pickles_and_counts_missing_frames(tmp_path, capsys, dataset):
    data, val, plans = dataset
    pred = tmp_path / "out.pkl"
    write_gptdriver_pickle(pred, plans.values())  # f4 failed: not in the pickle
    out = tmp_path / "m.json"
    code, stdout, _ = run(capsys, "evaluate", "--data", data, "--pred", pred, "--collision", "exact", "--out", out)
    assert code == 0, stdout
    metrics = json.loads(out.read_text())
    assert metrics["invalid_reasons"] == {"missing": 1} and metrics["collision_method"] == "exact"


def test_a_torn_last_line_is_a_warning_not_an_error(tmp_path, capsys, dataset):
    data, _, plans = dataset
    pred = tmp_path / "plans.jsonl"
    write_predictions(pred, plans.values())
    pred.write_bytes(pred.read_bytes()[:-15])
    code, stdout, stderr = run(capsys, "evaluate", "--data", data, "--pred", pred)
    assert code == 0 and "incomplete last line ignored" in stderr
    assert "2 of 9 plans invalid" in stdout


def test_user_errors_are_one_line_and_exit_1(tmp_path, capsys, dataset):
    data, _, plans = dataset
    good = tmp_path / "plans.jsonl"
    write_predictions(good, plans.values())
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"token": "f3", "trajectory": [[0, 1]]}\n')
    cases = [
        (["--data", tmp_path / "nowhere", "--pred", good], "no such dataset directory"),
        (["--data", data, "--pred", tmp_path / "none.jsonl"], "no such predictions file"),
        (["--data", data, "--pred", bad], "line 1 (frame 'f3'): field 'trajectory': List should have at least 6 items"),
        (["--data", data, "--pred", good, "--convention", "vad"], "unknown convention 'vad'"),
        (["--data", data, "--pred", good, "--collision", "pixels"], "unknown collision method 'pixels'"),
        (["--data", data, "--pred", good, "--split", "test"], "no split 'test'"),
        (["--data", data, "--pred", good, "--snap-small", "-1"], "snap_below_m must be a non-negative"),
    ]
    for args, message in cases:
        code, stdout, stderr = run(capsys, "evaluate", *args)
        assert code == 1 and message in stderr, (args, stderr)
        assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


def test_a_split_without_any_complete_future_is_an_error(tmp_path, capsys):
    import dataclasses

    from gptdriver.frames.types import Frame

    frame = make_frame(token="end-of-scene")
    truth = dataclasses.replace(frame.truth, future_mask=np.array([True, True, True, False, False, False]))
    data = write_dataset(
        tmp_path / "d", [Frame.build(frame.observation, truth)], source="test", splits={"val": ["scene-0"]}
    )
    pred = tmp_path / "p.jsonl"
    write_predictions(pred, [Plan("end-of-scene", None, failure="x")])
    code, _, stderr = run(capsys, "evaluate", "--data", data, "--pred", pred)
    assert code == 1 and "no frame of the split has a complete 6-step human future" in stderr


def test_sample_scores_an_even_spread_and_plans_outside_it_are_not_called_outside_the_split(tmp_path, capsys, dataset):
    from gptdriver.dataset import even_spread

    data, val, plans = dataset
    foreign = Plan("not-in-the-split", np.zeros((6, 2)))
    pred = tmp_path / "plans.jsonl"
    write_predictions(pred, [*plans.values(), foreign])
    out = tmp_path / "metrics.json"
    code, stdout, _ = run(capsys, "evaluate", "--data", data, "--pred", pred, "--sample", 3, "--out", out)
    assert code == 0, stdout
    chosen = even_spread(val, 3)
    assert [f.token for f in chosen] == ["f3", "f6", "f9"]  # one frame of each val scene
    metrics = json.loads(out.read_text())
    assert metrics["frames"] == 3 and metrics["sample"] == 3
    assert metrics["l2"] == pytest.approx(evaluate_plans(chosen, plans).to_dict()["l2"])
    assert metrics["unmatched_predictions"] == 1  # only the frame of no split, not the 6 left out
    assert "even spread of 3 of the 9 frames" in stdout


def test_report_sample_scores_every_planner_on_the_same_frames(tmp_path, capsys, dataset):
    data, val, plans = dataset
    pred = tmp_path / "plans.jsonl"
    write_predictions(pred, plans.values())
    code, stdout, _ = run(
        capsys,
        "report",
        "--data",
        data,
        "--pred",
        pred,
        "--pred",
        pred,
        "--name",
        "a",
        "--name",
        "b",
        "--sample",
        2,
        "--out",
        tmp_path / "r",
    )
    assert code == 0, stdout
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert {m["frames"] for m in metrics.values()} == {2}
