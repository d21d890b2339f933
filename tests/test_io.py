"""gptdriver.io: atomic writes leave the old file or the new one, never half; pickles cannot run code."""

import os
import pickle

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.io import atomic_output, load_pickle, write_json_atomically, write_text_atomically
from gptdriver.safejson import read as read_json


def test_a_write_replaces_the_file_and_leaves_nothing_beside_it(tmp_path):
    target = tmp_path / "out" / "metrics.json"
    write_json_atomically(target, {"l2": 1.5})
    write_json_atomically(target, {"l2": 0.5})
    assert read_json(target, "metrics") == {"l2": 0.5}
    assert sorted(p.name for p in target.parent.iterdir()) == ["metrics.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_partial(tmp_path):
    target = tmp_path / "report.md"
    write_text_atomically(target, "old\n")
    with pytest.raises(RuntimeError), atomic_output(target) as partial:
        partial.write_text("half a rep")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]


def test_nan_is_refused_when_asked_and_the_old_file_stays(tmp_path):
    target = tmp_path / "metrics.json"
    write_json_atomically(target, {"l2": 1.0})
    with pytest.raises(ValueError):
        write_json_atomically(target, {"l2": float("nan")}, allow_nan=False)
    assert read_json(target, "metrics") == {"l2": 1.0}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_outputs_get_ordinary_permissions_not_private_ones(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    target = tmp_path / "episode.json"
    write_text_atomically(target, "{}\n")
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_pickle_of_arrays_loads(tmp_path):
    path = tmp_path / "cache.pkl"
    path.write_bytes(pickle.dumps({"token": {"gt_boxes": np.zeros((2, 7))}}))
    assert load_pickle(path)["token"]["gt_boxes"].shape == (2, 7)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo owned",))


@pytest.mark.parametrize(
    "payload, message",
    [
        (pickle.dumps({"token": _RunsCode()}), "refusing to load"),
        (pickle.dumps({"token": np.zeros(3)})[:-5], "corrupt or truncated"),
    ],
    ids=["code", "truncated"],
)
def test_a_hostile_or_truncated_pickle_is_a_one_line_error_naming_the_file(tmp_path, payload, message):
    path = tmp_path / "cache.pkl"
    path.write_bytes(payload)
    with pytest.raises(GptDriverError, match=message) as error:
        load_pickle(path, "GPT-Driver cache pickle")
    assert str(path) in str(error.value) and "\n" not in str(error.value)
