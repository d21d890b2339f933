"""Prediction files: JSON lines and GPT-Driver's pickle, round trips and every way they can be wrong."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from gptdriver.dataset.predictions import (
    PredictionFileError,
    TornLineWarning,
    read_any_predictions,
    read_gptdriver_pickle,
    read_predictions,
    write_gptdriver_pickle,
    write_predictions,
)
from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import Plan

TRAJECTORY = np.column_stack([np.linspace(0.1, 0.6, 6), np.linspace(2.5, 15.0, 6)])


def full_plan(token="a"):
    return Plan(
        token=token,
        trajectory=TRAJECTORY,
        text="Thoughts: ...\nTrajectory: [(0.10,2.50)]",
        meta_action="MOVE FORWARD WITH A CONSTANT SPEED",
        notable_objects=["car at (1.00,8.00)"],
        prompt_tokens=812,
        completion_tokens=64,
        latency_s=0.25,
    )


def test_jsonl_round_trip_keeps_every_field(tmp_path):
    path = tmp_path / "p.jsonl"
    plans = [full_plan("a"), Plan("b", None, failure="parse error: no trajectory"), Plan("c", TRAJECTORY + 1.0)]
    assert write_predictions(path, iter(plans)) == 3
    read = read_predictions(path)
    assert list(read) == ["a", "b", "c"]
    for plan in plans:
        got = read[plan.token]
        if plan.trajectory is None:
            assert got.trajectory is None
        else:
            np.testing.assert_array_equal(got.trajectory, plan.trajectory)
        for name in (
            "failure",
            "text",
            "meta_action",
            "notable_objects",
            "prompt_tokens",
            "completion_tokens",
            "latency_s",
        ):
            assert getattr(got, name) == getattr(plan, name), name
    assert json.loads(path.read_text().splitlines()[1]) == {
        "token": "b",
        "trajectory": None,
        "failure": "parse error: no trajectory",
    }


def test_append_adds_records_and_cuts_a_torn_tail_first(tmp_path):
    path = tmp_path / "p.jsonl"
    write_predictions(path, [full_plan("a")])
    with open(path, "a") as handle:
        handle.write('{"token": "b", "trajec')  # a writer killed mid-record
    with pytest.warns(TornLineWarning, match="incomplete last line"):
        write_predictions(path, [full_plan("c")], append=True)
    assert list(read_predictions(path)) == ["a", "c"]
    write_predictions(path, [full_plan("d")], append=True)
    assert list(read_predictions(path)) == ["a", "c", "d"]
    write_predictions(path, [full_plan("e")])  # not appending: starts over
    assert list(read_predictions(path)) == ["e"]


def test_a_torn_final_line_is_reported_and_ignored(tmp_path):
    path = tmp_path / "p.jsonl"
    write_predictions(path, [full_plan("a"), full_plan("b")])
    path.write_bytes(path.read_bytes()[:-20])  # cut inside the last record, no newline
    with pytest.warns(TornLineWarning, match=r"line 2: incomplete last line"):
        plans = read_predictions(path)
    assert list(plans) == ["a"]


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json", "line 2: not valid JSON"),
        ("[1, 2]", "line 2: expected a JSON object"),
        ('{"trajectory": null}', "line 2: 'token' must be a non-empty string"),
        ('{"token": "x"}', r"line 2 \(frame 'x'\): no 'trajectory'"),
        (
            '{"token": "x", "trajectory": [[1, 2], [3, 4]]}',
            r"frame 'x'\): field 'trajectory': List should have at least 6 items",
        ),
        (
            '{"token": "x", "trajectory": [[1, "a"], [1, 2], [1, 2], [1, 2], [1, 2], [1, 2]]}',
            r"field 'trajectory\[0\]\[1\]': Input should be a valid number",
        ),
        (
            '{"token": "x", "trajectory": [[NaN, 1], [1, 2], [1, 2], [1, 2], [1, 2], [1, 2]]}',
            "NaN is not a JSON number",
        ),
        ('{"token": "x", "trajectory": null, "failure": 3}', "field 'failure': Input should be a valid string"),
        (
            '{"token": "x", "trajectory": null, "prompt_tokens": -1}',
            "field 'prompt_tokens': Input should be greater than or equal to 0",
        ),
        (
            '{"token": "x", "trajectory": null, "latency_s": "slow"}',
            "field 'latency_s': Input should be a valid number",
        ),
        (
            '{"token": "x", "trajectory": null, "notable_objects": "car"}',
            "field 'notable_objects': Input should be a valid list",
        ),
        ('{"token": "a", "trajectory": null}', "line 2: frame 'a' already predicted on line 1"),
    ],
)
def test_malformed_lines_are_errors_naming_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.jsonl"
    write_predictions(path, [full_plan("a")])
    with open(path, "a") as handle:
        handle.write(line + "\n" + json.dumps({"token": "z", "trajectory": None, "failure": "f"}) + "\n")
    with pytest.raises(PredictionFileError, match=message) as error:
        read_predictions(path)
    assert str(path) in str(error.value)


def test_a_broken_line_in_the_middle_is_not_taken_for_a_torn_one(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_text('{"token": "a", "trajectory": null}\n{"tok\n{"token": "b", "trajectory": null}')
    with pytest.raises(PredictionFileError, match="line 2: not valid JSON"):
        read_predictions(path)


def test_blank_lines_are_skipped_and_a_null_trajectory_gets_a_reason(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_text('\n{"token": "a", "trajectory": null}\n\n')
    assert read_predictions(path)["a"].failure == "no trajectory (no reason given)"


def test_missing_or_unreadable_files_are_clear_errors(tmp_path):
    with pytest.raises(PredictionFileError, match="no such predictions file"):
        read_predictions(tmp_path / "nope.jsonl")
    with pytest.raises(PredictionFileError, match="is a directory"):
        read_predictions(tmp_path)


def test_writing_a_malformed_plan_is_refused(tmp_path):
    with pytest.raises(PredictionFileError, match=r"frame 'x': trajectory has shape \(5, 2\)"):
        write_predictions(tmp_path / "p.jsonl", [Plan("x", np.zeros((5, 2)))])
    bad = np.zeros((6, 2))
    bad[2, 1] = np.nan
    with pytest.raises(PredictionFileError, match="NaN or inf; store a failure instead"):
        write_predictions(tmp_path / "p.jsonl", [Plan("x", bad)])


def test_gptdriver_pickle_round_trip(tmp_path):
    path = tmp_path / "out.pkl"
    plans = [Plan("a", TRAJECTORY), Plan("b", None, failure="timeout"), Plan("c", TRAJECTORY * 2)]
    assert write_gptdriver_pickle(path, plans) == 2
    with open(path, "rb") as handle:
        raw = pickle.load(handle)
    assert set(raw) == {"a", "c"} and raw["a"].shape == (6, 2) and raw["a"].dtype == np.float32
    read = read_gptdriver_pickle(path)
    assert set(read) == {"a", "c"}  # GPT-Driver's format has no place for failures
    np.testing.assert_allclose(read["c"].trajectory, TRAJECTORY * 2, rtol=1e-6)
    assert read_any_predictions(path).keys() == read.keys()


@pytest.mark.parametrize(
    "value, message",
    [
        (np.zeros((7, 2)), r"shape \(7, 2\)"),
        ("garbage", "not numeric"),
        (np.full((6, 2), np.inf), "NaN or inf"),
        (np.ones((6, 2), dtype=bool), "not numeric"),
        (np.full((6, 2), 1e300), "beyond 10000 m"),
    ],
)
def test_unusable_pickle_values_are_errors_naming_the_token_as_in_jsonl(tmp_path, value, message):
    path = tmp_path / "out.pkl"
    with open(path, "wb") as handle:
        pickle.dump({"a": np.zeros((6, 2)), "b": value}, handle)
    with pytest.raises(PredictionFileError, match=f"out.pkl: frame 'b': .*{message}"):
        read_gptdriver_pickle(path)


def test_bad_pickles_are_clear_errors(tmp_path):
    path = tmp_path / "out.pkl"
    path.write_bytes(pickle.dumps([np.zeros((6, 2))]))
    with pytest.raises(PredictionFileError, match="expected a dict of token"):
        read_gptdriver_pickle(path)
    path.write_bytes(pickle.dumps({3: np.zeros((6, 2))}))
    with pytest.raises(PredictionFileError, match="keys must be non-empty token strings"):
        read_gptdriver_pickle(path)
    path.write_bytes(pickle.dumps({"a": np.zeros((6, 2))})[:-5])
    with pytest.raises(GptDriverError, match="corrupt or truncated"):
        read_gptdriver_pickle(path)
    with pytest.raises(GptDriverError, match="no such"):
        read_gptdriver_pickle(tmp_path / "missing.pkl")


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickles_cannot_run_code(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"a": _Exploit()}))
    with pytest.raises(GptDriverError, match="refusing to load"):
        read_gptdriver_pickle(path)
