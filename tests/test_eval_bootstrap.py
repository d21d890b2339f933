"""The bootstrap over whole scenes: intervals, paired differences, bad input, and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.dataset.predictions import write_predictions
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.bootstrap import per_frame_averages, scene_means, scene_spread
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.frames.plan import Plan
from gptdriver.testing import make_frame


def frames(scenes=4, per_scene=3):
    return [
        make_frame(token=f"s{s}-f{i}", scene_id=f"s{s}", speed=3.0 + i, objects=[{"xy": (20.0, 40.0)}])
        for s in range(scenes)
        for i in range(per_scene)
    ]


def result(frames, offset_of):
    """Each frame's plan is its human future moved sideways by offset_of(frame) metres."""
    plans = {f.token: Plan(f.token, f.truth.future + [offset_of(f), 0.0]) for f in frames}
    return evaluate_plans(frames, plans)


def scene_of(frames):
    return {f.token: f.scene_id for f in frames}


def test_per_frame_averages_are_the_headline_average():
    scored = frames()
    evaluated = result(scored, lambda f: 0.3 * int(f.scene_id[1:]))
    l2, collision = per_frame_averages(evaluated)
    assert l2.shape == (len(scored),) and l2.mean() == pytest.approx(evaluated.l2["avg"])
    assert collision.mean() == pytest.approx(evaluated.collision["avg"])


def test_a_constant_difference_has_no_spread_and_scene_values_spread_over_their_range():
    scored = frames()
    reference = result(scored, lambda f: 0.5 * int(f.scene_id[1:]))  # 0, 0.5, 1.0, 1.5 m by scene
    shifted = result(scored, lambda f: 0.5 * int(f.scene_id[1:]) + 1.0)
    spread = scene_spread({"ref": reference, "shifted": shifted}, scene_of(scored), resamples=500)
    assert spread["ref"].l2_difference is None and spread["ref"].scenes == 4
    difference = spread["shifted"].l2_difference
    assert difference.mean == pytest.approx(1.0) and difference.low == pytest.approx(1.0)
    assert difference.high == pytest.approx(1.0)  # paired: the scenes' own spread cancels
    own = spread["ref"].l2
    assert own.mean == pytest.approx(0.75) and 0.0 <= own.low < 0.75 < own.high <= 1.5


def test_resampling_keeps_a_scenes_frames_together():
    """Three frames per scene: a resample's mean is always a mean of whole scenes."""
    values = np.array([[0.0], [0.0], [0.0], [3.0], [3.0], [3.0]])
    means = scene_means(values, np.array(["a", "a", "a", "b", "b", "b"]), resamples=200, seed=1)
    assert set(np.round(means[:, 0], 6)) <= {0.0, 1.5, 3.0}
    again = scene_means(values, np.array(["a", "a", "a", "b", "b", "b"]), resamples=200, seed=1)
    assert np.array_equal(means, again)  # seeded


def test_one_scene_gives_a_point_interval():
    scored = frames(scenes=1)
    spread = scene_spread({"only": result(scored, lambda f: 0.4)}, scene_of(scored), resamples=50)
    assert spread["only"].l2.low == spread["only"].l2.high == pytest.approx(spread["only"].l2.mean)


def test_bad_input_is_a_one_line_error():
    scored = frames()
    a, b = result(scored, lambda f: 0.0), result(scored[:-1], lambda f: 0.0)
    with pytest.raises(GptDriverError, match="evaluated on other frames"):
        scene_spread({"a": a, "b": b}, scene_of(scored))
    with pytest.raises(GptDriverError, match="frame s3-f2: no scene for the bootstrap"):
        scene_spread({"a": a}, scene_of(scored[:-1]))
    with pytest.raises(GptDriverError, match="at least 1 resample"):
        scene_spread({"a": a}, scene_of(scored), resamples=0)


def test_report_prints_and_writes_the_spread(tmp_path, capsys):
    scored = frames()
    data = tmp_path / "data"
    write_dataset(data, scored, source="test", splits={"train": [], "val": sorted({f.scene_id for f in scored})})
    near, far = tmp_path / "near.jsonl", tmp_path / "far.jsonl"
    write_predictions(near, [Plan(f.token, f.truth.future + [0.2, 0.0]) for f in scored])
    write_predictions(far, [Plan(f.token, f.truth.future + [0.2 + 0.1 * int(f.scene_id[1:]), 0.0]) for f in scored])
    out = tmp_path / "report"
    assert main(["report", "--data", str(data), "--pred", str(near), "--pred", str(far), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "far: L2 avg 0.35 m" in printed and "L2 minus near's +0.15 m (95 % over scenes" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["near"]["scene_bootstrap"]["l2_avg_difference"] is None
    difference = metrics["far"]["scene_bootstrap"]["l2_avg_difference"]
    assert difference["mean"] == pytest.approx(0.15) and 0.0 <= difference["low"] < 0.15 < difference["high"] <= 0.3
    assert metrics["far"]["scene_bootstrap"]["scenes"] == 4
    assert (
        "Spread over scenes (95 % bootstrap over 4 scenes; differences against near)" in (out / "report.md").read_text()
    )
    assert main(["report", "--data", str(data), "--pred", str(near), "--resamples", "0", "--out", str(out)]) == 2
