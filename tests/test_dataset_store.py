"""The dataset store: round trip, damaged files, atomic writes, and scene-level splits."""

from __future__ import annotations

import json

import numpy as np
import pytest

import gptdriver.dataset.store as store
from gptdriver.dataset import assign_splits, load_dataset, read_manifest, sample_scenes, write_dataset
from gptdriver.errors import DatasetError, GptDriverError
from gptdriver.testing.factory import make_frame


def _frames(scenes: int = 4, per_scene: int = 3):
    frames = []
    for s in range(scenes):
        for k in range(per_scene):
            objects = [{"xy": (3.5 * (j - 1), 8.0 * j + k), "velocity": (0.0, 2.0 + j)} for j in range(k)]
            if k == 2:
                objects[-1]["category"] = "truck"
                objects[-1]["predicted_mask"] = [True, True, True, False, False, False]
            frames.append(
                make_frame(
                    token=f"s{s}-t{k}", scene_id=f"scene-{s}", speed=5.0 + s + k, objects=objects, timestamp=0.5 * k
                )
            )
    return frames


def test_round_trip_gives_equal_arrays(tmp_path):
    frames = _frames()
    path = write_dataset(tmp_path / "ds", frames, source="test", config={"a": 1}, seed=3)
    dataset = load_dataset(path)
    assert [f.token for f in dataset.frames] == [f.token for f in frames]
    for a, b in zip(frames, dataset.frames):
        assert a.observation.scene_id == b.observation.scene_id and a.command == b.command
        assert a.objects.categories == b.objects.categories
        for get in (
            lambda f: f.ego.history,
            lambda f: f.ego.velocity,
            lambda f: f.objects.boxes,
            lambda f: f.objects.predicted_future,
            lambda f: f.objects.predicted_mask,
            lambda f: f.truth.future,
            lambda f: f.truth.object_future,
            lambda f: f.truth.object_future_mask,
            lambda f: f.truth.object_future_yaw,
        ):
            np.testing.assert_array_equal(get(a), get(b))
        assert a.ego.can_speed == b.ego.can_speed and a.observation.timestamp == b.observation.timestamp
    manifest = dataset.manifest
    assert manifest["source"] == "test" and manifest["seed"] == 3 and manifest["config"] == {"a": 1}
    assert manifest["counts"]["frames"] == len(frames) and manifest["counts"]["categories"]["truck"] == 4


def test_existing_dataset_needs_overwrite(tmp_path):
    path = write_dataset(tmp_path / "ds", _frames(2, 1), source="test")
    with pytest.raises(DatasetError, match="already exists"):
        write_dataset(path, _frames(3, 1), source="test")
    write_dataset(path, _frames(3, 1), source="test", overwrite=True)
    assert len(load_dataset(path).frames) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no staging or retired copies left


def test_repeated_tokens_are_refused(tmp_path):
    frames = _frames(1, 1) * 2
    with pytest.raises(DatasetError, match="unique"):
        write_dataset(tmp_path / "ds", frames, source="test")


def test_interrupted_write_leaves_no_dataset_directory(tmp_path, monkeypatch):
    def explode(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(store.pq, "write_table", explode)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_dataset(tmp_path / "ds", _frames(), source="test")
    assert list(tmp_path.iterdir()) == []


def test_interrupted_overwrite_keeps_the_old_dataset(tmp_path, monkeypatch):
    path = write_dataset(tmp_path / "ds", _frames(2, 1), source="test")
    monkeypatch.setattr(store, "frames_to_table", lambda frames: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        write_dataset(path, _frames(), source="test", overwrite=True)
    assert len(load_dataset(path).frames) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.fixture()
def dataset_dir(tmp_path):
    return write_dataset(tmp_path / "ds", _frames(), source="test")


def test_truncated_parquet_names_the_file(dataset_dir):
    frames_file = dataset_dir / "frames.parquet"
    frames_file.write_bytes(frames_file.read_bytes()[: frames_file.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"frames\.parquet"):
        load_dataset(dataset_dir)


def test_garbage_parquet_names_the_file(dataset_dir):
    (dataset_dir / "frames.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(DatasetError, match=r"frames\.parquet"):
        load_dataset(dataset_dir)


def test_parquet_of_another_shape_names_the_file(dataset_dir):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"token": ["a"]}), dataset_dir / "frames.parquet")
    with pytest.raises(DatasetError, match=r"frames\.parquet.*missing columns"):
        load_dataset(dataset_dir)


def test_parquet_with_wrong_column_types_names_the_file(dataset_dir):
    import pyarrow.parquet as pq

    table = pq.read_table(dataset_dir / "frames.parquet")
    index = table.schema.get_field_index("ego_history")
    table = table.set_column(index, "ego_history", table.column("token"))  # strings, not a list
    pq.write_table(table, dataset_dir / "frames.parquet")
    with pytest.raises(DatasetError, match=r"frames\.parquet.*ego_history"):
        load_dataset(dataset_dir)


def test_corrupt_manifest_names_the_file(dataset_dir):
    (dataset_dir / "manifest.json").write_text('{"schema_version": 1, ')
    with pytest.raises(DatasetError, match=r"manifest\.json"):
        load_dataset(dataset_dir)
    (dataset_dir / "manifest.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match=r"manifest\.json"):
        load_dataset(dataset_dir)


def test_missing_manifest_or_directory(dataset_dir, tmp_path):
    (dataset_dir / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_dataset(dataset_dir)
    with pytest.raises(DatasetError, match="no such dataset directory"):
        read_manifest(tmp_path / "nowhere")


def test_frame_count_must_match_the_manifest(dataset_dir):
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    manifest["counts"]["frames"] += 1
    (dataset_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="the manifest says"):
        load_dataset(dataset_dir)


def test_corrupt_splits_file_names_the_file(dataset_dir):
    (dataset_dir / "splits.json").write_text("{")
    with pytest.raises(DatasetError, match=r"splits\.json"):
        load_dataset(dataset_dir)


# --- splits --------------------------------------------------------------------------------------


def test_splits_are_disjoint_by_scene_and_deterministic(dataset_dir):
    scenes = [f"scene-{i}" for i in range(50)]
    splits = assign_splits(scenes, val_fraction=0.2, seed=7)
    assert set(splits["train"]).isdisjoint(splits["val"])
    assert sorted(splits["train"] + splits["val"]) == sorted(scenes) and len(splits["val"]) == 10
    assert assign_splits(reversed(scenes), val_fraction=0.2, seed=7) == splits  # order does not matter
    assert assign_splits(scenes, val_fraction=0.2, seed=8) != splits

    dataset = load_dataset(dataset_dir)
    train, val = dataset.split("train"), dataset.split("val")
    assert {f.scene_id for f in train}.isdisjoint({f.scene_id for f in val})
    assert len(train) + len(val) == len(dataset.frames) and val
    with pytest.raises(DatasetError, match="no split 'test'"):
        dataset.split("test")


def test_a_split_reads_only_its_own_rows(dataset_dir):
    """Planning val never decodes train: a damaged train row fails train alone, with its frame named."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    dataset = load_dataset(dataset_dir)
    val_tokens = [f.token for f in dataset.split("val")]
    train_scenes = set(dataset.splits["train"])
    table = pq.read_table(dataset_dir / "frames.parquet")
    scene_ids = table.column("scene_id").to_pylist()
    damaged = next(i for i, scene in enumerate(scene_ids) if scene in train_scenes)
    commands = table.column("command").to_pylist()
    commands[damaged] = "BACKWARD"
    table = table.set_column(table.schema.get_field_index("command"), "command", pa.array(commands))
    pq.write_table(table, dataset_dir / "frames.parquet")

    reopened = load_dataset(dataset_dir)
    assert reopened.scene_ids == scene_ids
    val = reopened.split("val")
    assert [f.token for f in val] == val_tokens and {f.scene_id for f in val}.isdisjoint(train_scenes)
    token = table.column("token")[damaged].as_py()
    with pytest.raises(DatasetError, match=rf"frames\.parquet: frame '{token}', field 'command'"):
        reopened.split("train")
    with pytest.raises(DatasetError, match="field 'command'"):
        _ = reopened.frames


def test_reading_rows_across_row_groups_gives_those_frames_alone(tmp_path, monkeypatch):
    """Rows read by number, through files written and read in groups of 4 rows, are the split's
    frames at those rows, in file order, whatever order they were asked in; a row past the end is named."""
    monkeypatch.setattr(store, "_READ_BATCH_ROWS", 4)
    frames = _frames(scenes=5, per_scene=3)
    dataset = load_dataset(write_dataset(tmp_path / "ds", frames, source="test", seed=1))
    import pyarrow.parquet as pq

    assert pq.ParquetFile(dataset.path / "frames.parquet").metadata.num_row_groups == 4  # 15 rows
    rows = dataset.rows("val")
    assert [frames[r].token for r in rows] == [f.token for f in dataset.split("val")]
    wanted = [14, 0, 3, 4, 9, 3]
    read = dataset.read(wanted)
    assert [f.token for f in read] == [frames[r].token for r in (0, 3, 4, 9, 14)]
    np.testing.assert_array_equal(read[-1].objects.predicted_mask, frames[14].objects.predicted_mask)
    np.testing.assert_array_equal(read[1].ego.history, frames[3].ego.history)
    assert dataset.read([]) == []
    with pytest.raises(DatasetError, match=r"frames\.parquet: rows 2 to 15 asked for, it has 15"):
        dataset.read([2, 15])
    with pytest.raises(DatasetError, match="no split 'test'"):
        dataset.rows("test")


def test_reading_a_dataset_leaves_pandas_unimported(dataset_dir):
    """pyarrow imports pandas for most conversions, and it stays resident (about 50 MiB) in the
    planner's process; reading frames goes around them."""
    import subprocess
    import sys

    script = (
        "import sys; from gptdriver.dataset import load_dataset; d = load_dataset(sys.argv[1]); "
        "assert d.split('val') and d.read(d.rows('train')[:2]) and d.frames; print('pandas' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", script, str(dataset_dir)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_split_fractions_are_checked():
    with pytest.raises(GptDriverError, match="val fraction"):
        assign_splits(["a", "b"], val_fraction=1.0)
    assert assign_splits(["a", "b"], val_fraction=0.01)["val"]  # both splits non-empty
    assert assign_splits(["a", "b"], val_fraction=0.0)["val"] == []


def test_sample_scenes_is_a_seeded_subset():
    scenes = [f"scene-{i}" for i in range(20)]
    subset = sample_scenes(scenes, 0.25, seed=1)
    assert len(subset) == 5 and set(subset) <= set(scenes)
    assert sample_scenes(list(reversed(scenes)), 0.25, seed=1) == subset
    assert sample_scenes(scenes, 0.01, seed=1) and len(sample_scenes(scenes, 1.0)) == 20
    with pytest.raises(GptDriverError, match="fraction"):
        sample_scenes(scenes, 0.0)


def test_even_spread_takes_evenly_spaced_items_and_all_when_short():
    from gptdriver.dataset import even_spread

    assert even_spread(list(range(10)), 4) == [0, 2, 5, 7]
    assert even_spread(list(range(3)), 5) == [0, 1, 2]
    with pytest.raises(GptDriverError, match="at least one frame"):
        even_spread([1, 2], 0)
