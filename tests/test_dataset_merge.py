import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.dataset.merge import merge_datasets
from gptdriver.errors import DatasetError
from gptdriver.testing import make_frame


def _dataset(path, prefix, scenes):
    frames = [make_frame(f"{prefix}-{s}-{i}", f"{prefix}-{s}", speed=5 + s) for s in range(scenes) for i in range(2)]
    splits = {"train": [f"{prefix}-{s}" for s in range(scenes - 1)], "val": [f"{prefix}-{scenes - 1}"]}
    return write_dataset(path, frames, source=prefix, splits=splits)


def test_merge_keeps_every_frame_and_each_scenes_split(tmp_path):
    a = _dataset(tmp_path / "a", "a", 3)
    b = _dataset(tmp_path / "b", "b", 2)
    merged = load_dataset(merge_datasets([a, b], tmp_path / "m"))
    assert len(merged.frames) == 10
    assert merged.splits["val"] == ["a-2", "b-1"]
    assert sorted(merged.splits["train"]) == ["a-0", "a-1", "b-0"]
    assert {f.token for f in merged.split("val")} == {"a-2-0", "a-2-1", "b-1-0", "b-1-1"}
    assert merged.manifest["source"] == "merged:a+b"


def test_merging_a_dataset_with_itself_is_refused(tmp_path):
    a = _dataset(tmp_path / "a", "a", 2)
    with pytest.raises(DatasetError, match="scene 'a-"):
        merge_datasets([a, a], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_merge_cli(tmp_path, capsys):
    a = _dataset(tmp_path / "a", "a", 2)
    b = _dataset(tmp_path / "b", "b", 2)
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m")]) == 0
    assert "8 frames" in capsys.readouterr().out
    assert main(["merge", str(a), str(tmp_path / "nope"), "--out", str(tmp_path / "m2")]) == 1
    assert "no such dataset" in capsys.readouterr().err
