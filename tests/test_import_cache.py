"""``gptdriver import gptdriver-cache``: GPT-Driver's cache pickle + split.json -> a dataset."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset
from gptdriver.errors import FrameError, GptDriverError
from gptdriver.evaluation.metrics import Convention
from gptdriver.frames.categories import OccupancyClass, occupancy_class
from gptdriver.sources.gptdriver_cache.convert import frame_to_cache_entry
from gptdriver.sources.gptdriver_cache.importer import import_gptdriver_cache
from gptdriver.testing import make_frame


def source_frames():
    objects = [
        {"category": "vehicle.car", "xy": (3.0, 12.0), "velocity": (0.0, 4.0), "yaw": 1.2},
        {"category": "human.pedestrian.adult", "xy": (-4.0, 6.0), "velocity": (1.0, 0.0), "size": (0.7, 0.6)},
        {"category": "movable_object.barrier", "xy": (6.0, 2.0), "size": (0.5, 2.0), "yaw": 0.3},
    ]
    return [make_frame(token=f"tok{i}", speed=4.0 + i, objects=objects[: 1 + i % 3]) for i in range(6)]


@pytest.fixture
def cache(tmp_path):
    frames = source_frames()
    pkl, split = tmp_path / "cached_nuscenes_info.pkl", tmp_path / "split.json"
    entries = {f.token: frame_to_cache_entry(f) for f in frames}
    entries["unsplit"] = frame_to_cache_entry(frames[0])
    pkl.write_bytes(pickle.dumps(entries))
    split.write_text(json.dumps({"train": ["tok0", "tok1", "tok2", "tok3"], "val": ["tok4", "tok5"]}))
    return frames, pkl, split, entries


def test_import_keeps_frames_splits_and_occupancy_classes(tmp_path, cache, capsys):
    frames, pkl, split, _ = cache
    out = tmp_path / "data"
    code = main(["import", "gptdriver-cache", "--pkl", str(pkl), "--split", str(split), "--out", str(out)])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    assert (
        "wrote 6 frames (train 4, val 2) in 6 scenes" in stdout and "1 tokens of the pickle are in no split" in stdout
    )
    dataset = load_dataset(out)
    assert dataset.manifest["source"] == "gptdriver-cache"
    assert dataset.manifest["map"] == "none: GPT-Driver's cache holds no map"
    assert all(f.observation.road_map is None for f in dataset.frames)
    assert [f.token for f in dataset.split("val")] == ["tok4", "tok5"]
    assert {f.scene_id for f in dataset.frames} == {f.token for f in frames}  # each token its own scene
    imported = {f.token: f for f in dataset.frames}
    for frame in frames:
        got = imported[frame.token]
        assert got.objects.categories == frame.objects.categories
        np.testing.assert_allclose(got.objects.boxes[:, [0, 1, 3, 4]], frame.objects.boxes[:, [0, 1, 3, 4]], atol=1e-5)
        # VAD's stored yaw converts back to our heading (mod 2 pi), repeated over the future.
        np.testing.assert_allclose(np.cos(got.objects.boxes[:, 6] - frame.objects.boxes[:, 6]), 1.0, atol=1e-6)
        np.testing.assert_allclose(got.truth.object_future, frame.truth.object_future, atol=1e-4)
        np.testing.assert_allclose(got.truth.object_future_yaw, got.objects.boxes[:, 6:7].repeat(6, axis=1))
        np.testing.assert_allclose(got.truth.future, frame.truth.future, atol=1e-5)
    classes = [occupancy_class(c) for c in imported["tok2"].objects.categories]
    assert classes == [OccupancyClass.VEHICLE, OccupancyClass.PEDESTRIAN, OccupancyClass.STATIC]
    assert OccupancyClass.PEDESTRIAN not in Convention.UNIAD.occupancy_classes


def test_a_scene_map_groups_frames_and_keeps_scenes_in_one_split(tmp_path, cache):
    _, pkl, split, _ = cache
    scene_map = tmp_path / "scenes.json"
    scene_map.write_text(json.dumps({f"tok{i}": f"scene-{i // 2}" for i in range(6)}))
    summary = import_gptdriver_cache(pkl, split, tmp_path / "data", scene_map=scene_map)
    assert summary.scenes == 3
    assert load_dataset(summary.path).splits == {"train": ["scene-0", "scene-1"], "val": ["scene-2"]}
    scene_map.write_text(json.dumps({f"tok{i}": "one-scene" for i in range(6)}))
    with pytest.raises(GptDriverError, match="scene 'one-scene' has frames in both 'train' and 'val'"):
        import_gptdriver_cache(pkl, split, tmp_path / "other", scene_map=scene_map)
    scene_map.write_text(json.dumps({"tok0": "a"}))
    with pytest.raises(GptDriverError, match="5 tokens have no scene"):
        import_gptdriver_cache(pkl, split, tmp_path / "other", scene_map=scene_map)


def test_wrong_array_shapes_name_the_token_and_field(tmp_path, cache):
    _, pkl, split, entries = cache
    entries["tok3"]["gt_agent_fut_trajs"] = np.zeros((len(entries["tok3"]["gt_names"]), 10))
    pkl.write_bytes(pickle.dumps(entries))
    with pytest.raises(FrameError, match="frame 'tok3', field 'gt_agent_fut_trajs': shape"):
        import_gptdriver_cache(pkl, split, tmp_path / "data")
    entries["tok3"] = [1, 2, 3]
    pkl.write_bytes(pickle.dumps(entries))
    with pytest.raises(GptDriverError, match="frame 'tok3': entry is a list, expected a dict of arrays"):
        import_gptdriver_cache(pkl, split, tmp_path / "data")


def run(capsys, *args):
    code = main(["import", "gptdriver-cache", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_user_errors_are_one_line_without_traceback(tmp_path, cache, capsys):
    _, pkl, split, entries = cache
    out = tmp_path / "data"
    code, text = run(capsys, "--pkl", tmp_path / "missing.pkl", "--split", split, "--out", out)
    assert code == 1 and "no such GPT-Driver cache pickle" in text and "Traceback" not in text

    corrupt = tmp_path / "corrupt.pkl"
    corrupt.write_bytes(pkl.read_bytes()[:100])
    code, text = run(capsys, "--pkl", corrupt, "--split", split, "--out", out)
    assert code == 1 and "corrupt or truncated GPT-Driver cache pickle" in text

    not_dict = tmp_path / "list.pkl"
    not_dict.write_bytes(pickle.dumps([1, 2]))
    code, text = run(capsys, "--pkl", not_dict, "--split", split, "--out", out)
    assert code == 1 and "expected a dict of sample token" in text

    extra = tmp_path / "extra.json"
    extra.write_text(json.dumps({"val": ["tok4", "ghost-1", "ghost-2"]}))
    code, text = run(capsys, "--pkl", pkl, "--split", extra, "--out", out)
    assert code == 1 and "2 tokens are not in" in text and "'ghost-1'" in text

    for bad, message in (
        ("not json", "unreadable split file"),
        ('["tok1"]', "expected an object of split name"),
        ('{"val": "tok1"}', "split 'val' must be a list of token strings"),
        ('{"train": ["tok1"], "val": ["tok1"]}', "token 'tok1' is listed in both 'train' and split 'val'"),
    ):
        extra.write_text(bad)
        code, text = run(capsys, "--pkl", pkl, "--split", extra, "--out", out)
        assert code == 1 and message in text, text

    out.mkdir()
    code, text = run(capsys, "--pkl", pkl, "--split", split, "--out", out)
    assert code == 1 and "already exists; pass --overwrite" in text
    code, text = run(capsys, "--pkl", pkl, "--split", split, "--out", out, "--overwrite")
    assert code == 0, text
