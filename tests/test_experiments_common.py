"""Experiment bookkeeping: the settings record guarding reruns, cells on disk, fractions, file names."""

from __future__ import annotations

import json

import pytest

from gptdriver.errors import GptDriverError
from gptdriver.experiments.common import CellStore, check_settings, file_name, fraction_label, parse_fractions


def test_settings_guard_reruns_only_once_there_are_results(tmp_path):
    out = tmp_path / "exp"
    settings = {"seed": 0, "model": {"size": 4, "lr": 0.1}}
    check_settings(out, "demo", settings, lambda: True)
    assert json.loads((out / "experiment.json").read_text()) == {"experiment": "demo", "settings": settings}
    check_settings(out, "demo", settings, lambda: True)  # the same settings: fine
    # An option added later at its default None leaves the results comparable.
    check_settings(out, "demo", {**settings, "model": {**settings["model"], "new_option": None}}, lambda: True)
    changed = {"seed": 0, "model": {"size": 8, "lr": 0.1}}
    with pytest.raises(GptDriverError, match=r"other settings \(model\.size: 4 -> 8\)"):
        check_settings(out, "demo", changed, lambda: True)
    # Nothing computed yet (a run that failed early): the new settings replace the old.
    check_settings(out, "demo", changed, lambda: False)
    assert json.loads((out / "experiment.json").read_text())["settings"] == changed
    with pytest.raises(GptDriverError, match="holds a 'demo' experiment, not 'other'"):
        check_settings(out, "other", changed, lambda: False)


def test_settings_refuse_a_directory_that_is_no_experiment(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(GptDriverError, match="holds no gptdriver experiment"):
        check_settings(tmp_path / "busy", "demo", {}, lambda: False)
    (tmp_path / "file").write_text("")
    with pytest.raises(GptDriverError, match="is a file"):
        check_settings(tmp_path / "file", "demo", {}, lambda: False)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "experiment.json").write_text("{not json")
    with pytest.raises(GptDriverError, match="not valid JSON"):
        check_settings(tmp_path / "bad", "demo", {}, lambda: False)


def test_cells_are_stored_and_found(tmp_path):
    store = CellStore(tmp_path)
    assert store.load("m", "fraction-0.1") is None and not store.any_results()
    store.save({"value": 1.5}, "m", "fraction-0.1")
    assert store.load("m", "fraction-0.1") == {"value": 1.5} and store.any_results()
    store.result_path("m", "broken").parent.mkdir(parents=True)
    store.result_path("m", "broken").write_text("[1, 2")
    with pytest.raises(GptDriverError, match="delete it and rerun"):
        store.load("m", "broken")


def test_fractions_and_names():
    assert parse_fractions("1, 0.1,0.01,0.1") == (0.01, 0.1, 1.0)
    for text, message in (
        ("0", r"not in \(0, 1\]"),
        ("1.5", r"not in \(0, 1\]"),
        ("ten", "not a number"),
        ("", "not a number"),
    ):
        with pytest.raises(GptDriverError, match=message):
            parse_fractions(text)
    assert [fraction_label(f) for f in (0.01, 0.1, 0.5, 1.0, 0.005)] == ["1%", "10%", "50%", "100%", "0.5%"]
    assert file_name("hf:models/Qwen 0.5B") == "hf_models_Qwen_0.5B" and file_name("../..") == "unnamed"
