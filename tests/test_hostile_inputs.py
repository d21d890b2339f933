"""Hostile and unlucky input to every JSON file the CLI reads: each is refused in one line naming the
file (and field), exits 1, and never shows a traceback; values that would score silently wrong are
errors or warning lines. The probe of issue 24 found these; the cases are crafted by fixtures."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from gptdriver import safejson
from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.dataset.predictions import PredictionFileError, read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.sources.gptdriver_cache.convert import frame_to_cache_entry
from gptdriver.testing import make_frame
from hostile_json import MALFORMED_DOCUMENTS, WRONG_TOP_LEVEL, hostile_json

ANY_BAD_DOCUMENT = {**MALFORMED_DOCUMENTS, **WRONG_TOP_LEVEL}
GOOD_TRAJECTORY = [[0.0, 2.5 * (i + 1)] for i in range(6)]


def _with(point, value):
    """GOOD_TRAJECTORY with its third point's x set to ``value``."""
    trajectory = [list(p) for p in GOOD_TRAJECTORY]
    trajectory[2][point] = value
    return trajectory


# Predictions lines that are JSON but not a prediction; each must be refused naming the field.
BAD_RECORDS = {
    "a boolean coordinate": ({"token": "f3", "trajectory": _with(0, True)}, "trajectory[2][0]"),
    "a 1e300 coordinate": ({"token": "f3", "trajectory": _with(1, 1e300)}, "trajectory[2][1]"),
    "a coordinate 10.001 km away": ({"token": "f3", "trajectory": _with(0, 10001.0)}, "trajectory[2][0]"),
    "a string coordinate": ({"token": "f3", "trajectory": _with(0, "1.0")}, "trajectory[2][0]"),
    "a null coordinate": ({"token": "f3", "trajectory": _with(0, None)}, "trajectory[2][0]"),
    "a point of three": ({"token": "f3", "trajectory": [[0, 1, 2]] * 6}, "trajectory[0]"),
    "five points": ({"token": "f3", "trajectory": GOOD_TRAJECTORY[:5]}, "trajectory"),
    "seven points": ({"token": "f3", "trajectory": GOOD_TRAJECTORY + [[0, 1]]}, "trajectory"),
    "a flat trajectory": ({"token": "f3", "trajectory": [0.0] * 6}, "trajectory[0]"),
    "an object trajectory": ({"token": "f3", "trajectory": {"x": 1}}, "trajectory"),
    "a numeric token": ({"token": 3, "trajectory": None}, "'token' must be a non-empty string"),
    "an empty token": ({"token": "", "trajectory": None}, "'token' must be a non-empty string"),
    "no trajectory": ({"token": "f3"}, "no 'trajectory'"),
    "a list failure": ({"token": "f3", "trajectory": None, "failure": ["x"]}, "failure"),
    "boolean prompt tokens": ({"token": "f3", "trajectory": None, "prompt_tokens": True}, "prompt_tokens"),
    "negative completion tokens": ({"token": "f3", "trajectory": None, "completion_tokens": -1}, "completion_tokens"),
    "float prompt tokens": ({"token": "f3", "trajectory": None, "prompt_tokens": 1.5}, "prompt_tokens"),
    "a boolean latency": ({"token": "f3", "trajectory": None, "latency_s": False}, "latency_s"),
    "a string meta action": ({"token": "f3", "trajectory": None, "meta_action": 7}, "meta_action"),
    "notable objects of numbers": ({"token": "f3", "trajectory": None, "notable_objects": [1]}, "notable_objects[0]"),
}

# manifest.json contents that are JSON objects but not a manifest.
BAD_MANIFESTS = {
    "counts as a list": ({"counts": [1]}, "counts"),
    "a string frame count": ({"counts": {"frames": "12"}}, "counts.frames"),
    "a boolean frame count": ({"counts": {"frames": True}}, "counts.frames"),
    "a negative frame count": ({"counts": {"frames": -1}}, "counts.frames"),
    "a numeric source": ({"source": 3}, "source"),
    "a string seed": ({"seed": "zero"}, "seed"),
    "a float seed": ({"seed": 1.5}, "seed"),
    "a string schema version": ({"schema_version": "1"}, "schema version '1'"),
    "no schema version": ({"schema_version": None}, "schema version None"),
}

# splits.json contents that are JSON but not splits.
BAD_SPLITS = {
    "a list of lists": ({"train": ["scene-0"], "val": [["scene-1"]]}, "val[0]"),
    "a number": ({"val": [3]}, "val[0]"),
    "a string for a list": ({"val": "scene-1"}, "val"),
    "null scene": ({"val": [None]}, "val[0]"),
    "an empty scene id": ({"val": [""]}, "val[0]"),
    "a boolean scene": ({"val": [True]}, "val[0]"),
    "a list at the top": ([["scene-0"]], "value"),
}

# GPT-Driver split files that are JSON but not a split file.
BAD_CACHE_SPLITS = {
    "a list of lists": ({"val": [["tok4"]]}, "split 'val' must be a list of token strings"),
    "a number token": ({"val": [4]}, "split 'val' must be a list of token strings"),
    "a boolean token": ({"val": [True]}, "split 'val' must be a list of token strings"),
    "an empty object": ({}, "expected an object of split name"),
    "a token in two splits": ({"train": ["tok1"], "val": ["tok1"]}, "listed in both"),
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """12 frames in 4 scenes, 3 in val, written once; tests copy what they break."""
    frames = [make_frame(token=f"f{i}", scene_id=f"scene-{i // 3}", speed=5.0) for i in range(12)]
    splits = {"train": ["scene-0"], "val": ["scene-1", "scene-2", "scene-3"]}
    return write_dataset(tmp_path_factory.mktemp("data") / "d", frames, source="test", splits=splits)


@pytest.fixture()
def dataset_copy(dataset, tmp_path):
    import shutil

    return shutil.copytree(dataset, tmp_path / "copy")


@pytest.fixture()
def cache(tmp_path):
    frames = [make_frame(token=f"tok{i}", speed=4.0 + i) for i in range(6)]
    pkl = tmp_path / "cached_nuscenes_info.pkl"
    pkl.write_bytes(pickle.dumps({f.token: frame_to_cache_entry(f) for f in frames}))
    return pkl


def one_line_error(capsys, argv, *needles) -> str:
    """Run the CLI; assert exit 1 and a single ``error:`` line holding the needles, no traceback."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert code == 1, (argv, captured.out, err)
    assert "Traceback" not in err and len(err.splitlines()) == 1 and err.startswith("error:"), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


# --- predictions files --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ANY_BAD_DOCUMENT)
def test_a_hostile_predictions_line_is_one_line_error(dataset, tmp_path, capsys, name):
    if not ANY_BAD_DOCUMENT[name].strip():
        pytest.skip("a blank line is skipped by design")
    pred = tmp_path / "p.jsonl"
    good = json.dumps({"token": "f3", "trajectory": GOOD_TRAJECTORY})
    # In the middle of the file, so it cannot pass for a torn last line.
    bad = ANY_BAD_DOCUMENT[name].replace(b"\n", b" ")
    pred.write_bytes(good.encode() + b"\n" + bad + b"\n" + good.replace("f3", "f4").encode() + b"\n")
    one_line_error(capsys, ["evaluate", "--data", dataset, "--pred", pred], f"{pred}, line 2")


@pytest.mark.parametrize("name", BAD_RECORDS)
def test_a_predictions_record_of_the_wrong_type_names_the_field(dataset, tmp_path, capsys, name):
    record, field = BAD_RECORDS[name]
    pred = tmp_path / "p.jsonl"
    pred.write_text(json.dumps(record) + "\n")
    one_line_error(capsys, ["evaluate", "--data", dataset, "--pred", pred], f"{pred}, line 1", field)


@pytest.mark.parametrize(
    "value, problem",
    [
        (np.full((6, 2), 1e300), "beyond 10000 m"),
        (np.ones((6, 2), dtype=bool), "not numeric"),
        (np.full((6, 2), np.nan), "NaN or inf"),
        (np.zeros((5, 2)), "shape (5, 2)"),
        ("text", "not numeric"),
        ({"x": 1}, "not numeric"),
    ],
)
def test_a_pickles_bad_values_are_refused_as_in_jsonl(dataset, tmp_path, capsys, value, problem):
    pred = tmp_path / "p.pkl"
    pred.write_bytes(pickle.dumps({"f3": np.zeros((6, 2)), "f4": value}))
    one_line_error(capsys, ["evaluate", "--data", dataset, "--pred", pred], "frame 'f4'", problem)


def test_an_empty_or_foreign_predictions_file_scores_with_a_warning(dataset, tmp_path, capsys):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["evaluate", "--data", str(dataset), "--pred", str(empty)]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "holds no plans" in err and "9 frames count as invalid" in err
    foreign = tmp_path / "foreign.jsonl"
    foreign.write_text(json.dumps({"token": "elsewhere", "trajectory": GOOD_TRAJECTORY}) + "\n")
    assert main(["evaluate", "--data", str(dataset), "--pred", str(foreign)]) == 0
    assert "none of its 1 plans is for one of the 9 frames" in capsys.readouterr().err


def test_the_torn_line_notice_is_a_cli_warning_line_not_a_python_warning(dataset, tmp_path, capsys):
    pred = tmp_path / "p.jsonl"
    pred.write_text(json.dumps({"token": "f3", "trajectory": GOOD_TRAJECTORY}) + '\n{"token": "f4", "traj')
    assert main(["evaluate", "--data", str(dataset), "--pred", str(pred)]) == 0
    err = capsys.readouterr().err
    assert err.startswith("warning:") and "incomplete last line" in err
    assert "TornLineWarning" not in err and "warnings.warn" not in err and ".py:" not in err


# --- dataset files: manifest.json and splits.json -------------------------------------------------


@pytest.mark.parametrize("file", ["manifest.json", "splits.json"])
@pytest.mark.parametrize("name", ANY_BAD_DOCUMENT)
def test_a_hostile_dataset_file_is_one_line_error(dataset_copy, capsys, file, name):
    (dataset_copy / file).write_bytes(ANY_BAD_DOCUMENT[name])
    one_line_error(capsys, ["info", dataset_copy], str(dataset_copy / file))


@pytest.mark.parametrize("name", BAD_MANIFESTS)
def test_a_manifest_of_the_wrong_types_names_the_field(dataset_copy, capsys, name):
    change, field = BAD_MANIFESTS[name]
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    (dataset_copy / "manifest.json").write_text(json.dumps({**manifest, **change}))
    one_line_error(capsys, ["info", dataset_copy], "manifest.json", field)


@pytest.mark.parametrize("name", BAD_SPLITS)
def test_splits_of_the_wrong_types_name_the_field(dataset_copy, capsys, name):
    splits, field = BAD_SPLITS[name]
    (dataset_copy / "splits.json").write_text(json.dumps(splits))
    one_line_error(capsys, ["info", dataset_copy], "splits.json", field)


def test_splits_naming_scenes_that_do_not_exist_warn_how_many_frames_are_in_no_split(dataset_copy, capsys):
    (dataset_copy / "splits.json").write_text(json.dumps({"train": ["scene-0"], "val": ["scene-9", "scene-8"]}))
    assert main(["info", str(dataset_copy)]) == 0
    err = capsys.readouterr().err
    assert "split 'val' names 2 scenes that have no frames" in err and "9 frames are in no split" in err
    (dataset_copy / "splits.json").write_text(json.dumps({"train": ["scene-0", "scene-1"], "val": ["scene-1"]}))
    assert main(["info", str(dataset_copy)]) == 0
    assert "scene 'scene-1' is in both split 'train' and 'val'" in capsys.readouterr().err


# --- import gptdriver-cache's split file ---------------------------------------------------------


@pytest.mark.parametrize("name", ANY_BAD_DOCUMENT)
def test_a_hostile_cache_split_file_is_one_line_error(cache, tmp_path, capsys, name):
    split = tmp_path / "split.json"
    split.write_bytes(ANY_BAD_DOCUMENT[name])
    one_line_error(
        capsys, ["import", "gptdriver-cache", "--pkl", cache, "--split", split, "--out", tmp_path / "o"], str(split)
    )


@pytest.mark.parametrize("name", BAD_CACHE_SPLITS)
def test_a_cache_split_file_of_the_wrong_types_is_one_line_error(cache, tmp_path, capsys, name):
    content, message = BAD_CACHE_SPLITS[name]
    split = tmp_path / "split.json"
    split.write_text(json.dumps(content))
    one_line_error(
        capsys, ["import", "gptdriver-cache", "--pkl", cache, "--split", split, "--out", tmp_path / "o"], message
    )


# --- the reader itself, on generated input --------------------------------------------------------


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(document=hostile_json())
def test_the_safe_reader_returns_bounded_json_or_one_line_error(document):
    try:
        value = safejson.parse(document, "doc.json")
    except GptDriverError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("doc.json: ")
        return
    # What it returns is what json.loads would return, within the bounds.
    assert value == json.loads(document)
    assert safejson._depth(value) <= safejson.DEFAULT_LIMITS.max_depth


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(line=hostile_json())
def test_a_predictions_file_of_hostile_lines_reads_or_fails_in_one_line(tmp_path, line):
    path = tmp_path / "p.jsonl"
    path.write_bytes(line.replace(b"\n", b" ") + b"\n")
    try:
        plans = read_predictions(path)
    except PredictionFileError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return
    for plan in plans.values():  # anything accepted is a real plan or a stated failure
        assert plan.failure is not None or (np.isfinite(plan.trajectory).all() and np.abs(plan.trajectory).max() <= 1e4)


def test_limits_bound_the_size(tmp_path):
    with pytest.raises(GptDriverError, match="more than the 10 allowed"):
        safejson.parse(b"[1, 2, 3, 4, 5]", "x", limits=safejson.JsonLimits(max_bytes=10))
    big = tmp_path / "big.json"
    big.write_bytes(b"[" + b"1," * 20 + b"1]")
    with pytest.raises(GptDriverError, match="big.json: .* bytes, more than the 16 a split file may have"):
        safejson.read(big, "split file", limits=safejson.JsonLimits(max_bytes=16))
