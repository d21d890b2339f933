"""evaluate_plans: invalid plans counted and filled, exclusions, breakdowns, the near-stop pitfall."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.evaluation.occupancy import ego_cells
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import Frame
from gptdriver.testing import make_frame

TIMES = 0.5 * np.arange(1, 7)


def straight(token, speed=10.0, lateral_end=0.0, scene="s0"):
    future = np.column_stack([lateral_end * (TIMES / 3.0) ** 2, speed * TIMES])
    return make_frame(token=token, scene_id=scene, speed=speed, future=future)


def test_invalid_plans_are_counted_filled_with_constant_velocity_and_reported_apart():
    frames = [straight("ok"), straight("missing", speed=6.0), straight("failed", speed=4.0), straight("bad", speed=2.0)]
    human = {f.token: f.truth.future for f in frames}
    plans = {
        "ok": Plan("ok", human["ok"] + [0.5, 0.0]),  # 0.5 m off everywhere
        "failed": Plan("failed", None, failure="parse error"),
        "bad": Plan("bad", np.zeros((4, 2))),
    }
    result = evaluate_plans(frames, plans, "stp3")
    assert (result.frames, result.invalid, result.invalid_share) == (4, 3, 0.75)
    assert result.invalid_reasons == {
        "missing": 1,
        "parse error": 1,
        "malformed: trajectory has shape (4, 2), expected (6, 2)": 1,
    }
    assert result.valid.tolist() == [True, False, False, False]
    # The fallback is v * t along the ego velocity, which is exactly these straight human futures:
    # the filled frames have zero error, the valid one 0.5 m.
    assert result.l2["3s"] == pytest.approx(0.5 / 4)
    assert result.valid_only.frames == 1 and result.valid_only.l2["3s"] == pytest.approx(0.5)
    data = result.to_dict()
    assert data["fallback"] == "constant-velocity" and data["valid_only"]["frames"] == 1
    json.dumps(data, allow_nan=False)  # every number is finite or null


def test_frames_without_a_full_human_future_are_excluded_and_strangers_counted():
    partial = straight("partial")
    mask = np.array([True] * 4 + [False] * 2)
    partial = Frame.build(partial.observation, dataclasses.replace(partial.truth, future_mask=mask))
    frames = [straight("a"), partial]
    plans = {t: Plan(t, f.truth.future) for t, f in (("a", frames[0]), ("partial", partial))}
    plans["elsewhere"] = Plan("elsewhere", frames[0].truth.future)
    result = evaluate_plans(frames, plans, "uniad")
    assert result.frames == 1 and result.excluded_incomplete_future == 1 and result.unmatched_predictions == 1
    assert result.tokens == ["a"]


def test_no_valid_plans_leaves_valid_only_empty_not_nan():
    result = evaluate_plans([straight("a")], {}, "uniad")
    assert result.invalid_reasons == {"missing": 1}
    assert result.valid_only.frames == 0 and result.valid_only.l2["avg"] is None
    assert result.l2["avg"] == pytest.approx(0.0)


def test_breakdown_by_command_and_meta_action():
    frames = [straight("f1"), straight("f2", speed=5.0), straight("left", lateral_end=-6.0)]
    plans = {f.token: Plan(f.token, f.truth.future + [1.0, 0.0]) for f in frames}
    plans["f2"] = Plan("f2", None, failure="timeout")
    result = evaluate_plans(frames, plans, "uniad")
    assert set(result.by_command) == {"FORWARD", "LEFT"}
    assert (result.by_command["FORWARD"].frames, result.by_command["FORWARD"].invalid) == (2, 1)
    assert result.by_command["LEFT"].l2["1s"] == pytest.approx(1.0)
    assert result.by_meta_action is not None and result.meta_action_note is None
    assert sum(g.frames for g in result.by_meta_action.values()) == 3
    assert "TURN LEFT WITH A CONSTANT SPEED" in result.by_meta_action
    assert result.to_dict()["by_command"]["FORWARD"]["invalid"] == 1


def near_stop_frame():
    """A stopped ego; a car whose rear edge covers the grid row just ahead of the ego's cells at rest."""
    # The ego box at rest covers rows 96-103; car corners at y = 2.6 m round to row 95.
    human = np.tile([-3.5, 0.0], (6, 1))  # the human edges left, clear of the car
    return make_frame(token="stop", speed=0.0, future=human, objects=[{"xy": (0.0, 2.6 + 2.25), "size": (4.5, 1.9)}])


def test_near_stopped_ego_flickers_on_the_grid_and_snapping_removes_it():
    rows_at_rest, _ = ego_cells(np.zeros((1, 2)))
    rows_a_millimetre_ahead, _ = ego_cells(np.array([[0.0, 0.001]]))
    assert rows_at_rest.min() == 96 and rows_a_millimetre_ahead.min() == 95  # 1 mm moves the box a whole cell

    frame = near_stop_frame()
    at_rest = {"stop": Plan("stop", np.zeros((6, 2)))}
    creeping = {"stop": Plan("stop", np.tile([0.0, 0.001], (6, 1)))}
    assert evaluate_plans([frame], at_rest, "stp3").collision["avg"] == 0.0
    assert evaluate_plans([frame], creeping, "stp3").collision["avg"] == 100.0
    snapped = evaluate_plans([frame], creeping, "stp3", snap_below_m=0.01)
    assert snapped.collision["avg"] == 0.0 and snapped.to_dict()["snap_below_m"] == 0.01
    # Box against box, the millimetre changes nothing: the box ends 6 cm short of the car.
    assert evaluate_plans([frame], creeping, "stp3", "exact").collision["avg"] == 0.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"convention": "vad"}, "unknown convention 'vad'"),
        ({"collision": "raster"}, "unknown collision method 'raster'"),
        ({"snap_below_m": -1.0}, "snap_below_m must be a non-negative"),
    ],
)
def test_bad_arguments_are_clear_errors(kwargs, message):
    with pytest.raises(GptDriverError, match=message):
        evaluate_plans([straight("a")], {}, **kwargs)
