"""gptdriver import nuscenes against the real nuscenes-devkit, on a tiny database the test writes.

Run in the nuScenes environment (numpy<2): bash .ci/nuscenes-tests
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.nuscenes
pytest.importorskip("nuscenes", reason="needs the [nuscenes] extra: run bash .ci/nuscenes-tests")

from gptdriver.cli import main  # noqa: E402
from gptdriver.dataset import load_dataset  # noqa: E402
from gptdriver.frames.types import Command  # noqa: E402
from gptdriver.sources.gptdriver_cache.convert import frame_from_cache_entry  # noqa: E402
from gptdriver.sources.nuscenes import NuScenesImportConfig, load_nuscenes_frames  # noqa: E402

VERSION = "v1.0-mini"
T0 = 1_533_000_000_000_000  # microseconds
LIDAR_OFFSET = 0.943  # LIDAR_TOP sits this far ahead of the ego pose (rear axle), as on the real car
RADIUS, OMEGA = 50.0, 0.2  # scene B: a left turn at 10 m/s


def _yaw_quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


# LIDAR_TOP is turned -90 degrees about z from the ego frame: its x points right, y forward.
LIDAR_ROTATION = _yaw_quaternion(-math.pi / 2)


class _Tables:
    """nuScenes tables as lists of records, written as the JSON files the devkit loads."""

    def __init__(self):
        self.tables = {
            name: []
            for name in (
                "category",
                "attribute",
                "visibility",
                "instance",
                "sensor",
                "calibrated_sensor",
                "ego_pose",
                "log",
                "scene",
                "sample",
                "sample_data",
                "sample_annotation",
                "map",
            )
        }

    def add(self, table: str, **record) -> str:
        self.tables[table].append(record)
        return record["token"]

    def chain(self, table: str, tokens: list[str]) -> None:
        """Set prev/next links along ``tokens``."""
        by_token = {r["token"]: r for r in self.tables[table]}
        for i, token in enumerate(tokens):
            by_token[token]["prev"] = tokens[i - 1] if i else ""
            by_token[token]["next"] = tokens[i + 1] if i + 1 < len(tokens) else ""

    def write(self, root: Path) -> None:
        (root / VERSION).mkdir(parents=True)
        for name, records in self.tables.items():
            (root / VERSION / f"{name}.json").write_text(json.dumps(records))


def add_scene(db: _Tables, name: str, log: str, sensor: str, ego_states, objects) -> list[str]:
    """A scene of len(ego_states) samples 0.5 s apart. ego_states: (x, y, yaw) of the ego pose.

    objects: (instance token, category token, size wlh, {sample index: (x, y, z, yaw)}).
    """
    scene_token = f"{name}-token"
    samples = []
    for k, (x, y, yaw) in enumerate(ego_states):
        stamp = T0 + 500_000 * k
        sample = db.add("sample", token=f"{name}-s{k}", timestamp=stamp, scene_token=scene_token, prev="", next="")
        pose = db.add(
            "ego_pose", token=f"{name}-ep{k}", timestamp=stamp, rotation=_yaw_quaternion(yaw), translation=[x, y, 0.0]
        )
        db.add(
            "sample_data",
            token=f"{name}-sd{k}",
            sample_token=sample,
            ego_pose_token=pose,
            calibrated_sensor_token=sensor,
            timestamp=stamp,
            fileformat="pcd",
            is_key_frame=True,
            height=0,
            width=0,
            filename=f"samples/LIDAR_TOP/{name}-{k}.pcd.bin",
            prev="",
            next="",
        )
        samples.append(sample)
    db.chain("sample", samples)
    for instance, category, size, states in objects:
        tokens = []
        for k, (x, y, z, yaw) in sorted(states.items()):
            tokens.append(
                db.add(
                    "sample_annotation",
                    token=f"{instance}-a{k}",
                    sample_token=samples[k],
                    instance_token=instance,
                    visibility_token="4",
                    attribute_tokens=[],
                    translation=[x, y, z],
                    size=list(size),
                    rotation=_yaw_quaternion(yaw),
                    prev="",
                    next="",
                    num_lidar_pts=5,
                    num_radar_pts=0,
                )
            )
        db.chain("sample_annotation", tokens)
        db.add(
            "instance",
            token=instance,
            category_token=category,
            nbr_annotations=len(tokens),
            first_annotation_token=tokens[0],
            last_annotation_token=tokens[-1],
        )
    db.add(
        "scene",
        token=scene_token,
        log_token=log,
        nbr_samples=len(samples),
        first_sample_token=samples[0],
        last_sample_token=samples[-1],
        name=name,
        description="",
    )
    return samples


def _circle_pose(t: float):
    """Scene B's ego: on a circle of 50 m round (0, 0), heading east at t = 0, turning left."""
    phi = -math.pi / 2 + OMEGA * t
    return RADIUS * math.cos(phi), RADIUS * math.sin(phi), phi + math.pi / 2


def _can_messages(root: Path, scene: str) -> None:
    can = root / "can_bus"
    can.mkdir(exist_ok=True)
    times = [T0 + 100_000 * i - 20_000 for i in range(60)]
    pose = [
        {
            "utime": u,
            "pos": [0, 0, 0],
            "orientation": [1, 0, 0, 0],
            "accel": [0.5, 0.1, 9.8],
            "rotation_rate": [0, 0, 0],
            "vel": [10.0 + 0.01 * i, 0, 0],
        }
        for i, u in enumerate(times)
    ]
    steer = [{"utime": u, "value": 0.1} for u in times]
    (can / f"{scene}_pose.json").write_text(json.dumps(pose))
    (can / f"{scene}_steeranglefeedback.json").write_text(json.dumps(steer))


def write_database(root: Path, with_can: bool = True, more_scenes=None) -> Path:
    """Scene A (scene-0061, mini_train): the ego drives north at 10 m/s, a car 10 m ahead keeps pace
    for 8 samples and a pedestrian stands 3 m right of the road. Scene B (scene-0103, mini_val):
    the ego turns left on a 50 m circle; a traffic cone is annotated once. ``more_scenes(db)`` may
    add scenes (logs log-a and log-b, LiDAR calibrations cs-a and cs-b are there to use)."""
    db = _Tables()
    for token, name in (
        ("cat-car", "vehicle.car"),
        ("cat-ped", "human.pedestrian.adult"),
        ("cat-cone", "movable_object.trafficcone"),
    ):
        db.add("category", token=token, name=name, description="")
    db.add("visibility", token="4", level="v80-100", description="")
    db.add("sensor", token="sensor-lidar", channel="LIDAR_TOP", modality="lidar")
    db.add(
        "calibrated_sensor",
        token="cs-a",
        sensor_token="sensor-lidar",
        translation=[LIDAR_OFFSET, 0.0, 1.84],
        rotation=LIDAR_ROTATION,
        camera_intrinsic=[],
    )
    db.add(
        "calibrated_sensor",
        token="cs-b",
        sensor_token="sensor-lidar",
        translation=[0.0, 0.0, 1.84],
        rotation=LIDAR_ROTATION,
        camera_intrinsic=[],
    )
    for log in ("log-a", "log-b"):
        db.add("log", token=log, logfile="", vehicle="n008", date_captured="2018-08-01", location="boston-seaport")
    db.add("map", token="map-1", log_tokens=["log-a", "log-b"], category="semantic_prior", filename="maps/tiny.png")

    north = [(100.0, 200.0 + 5.0 * k, math.pi / 2) for k in range(10)]
    car = {k: (100.0, 210.0 + 5.0 * k, 0.9, math.pi / 2) for k in range(8)}
    pedestrian = {k: (103.0, 220.0, 1.0, 0.0) for k in range(10)}
    add_scene(
        db,
        "scene-0061",
        "log-a",
        "cs-a",
        north,
        [("inst-car", "cat-car", (1.9, 4.5, 1.6), car), ("inst-ped", "cat-ped", (0.6, 0.7, 1.8), pedestrian)],
    )
    turn = [_circle_pose(0.5 * k) for k in range(8)]
    add_scene(
        db,
        "scene-0103",
        "log-b",
        "cs-b",
        turn,
        [("inst-cone", "cat-cone", (0.4, 0.4, 0.8), {0: (20.0, -45.0, 0.4, 0.0)})],
    )
    if more_scenes is not None:
        more_scenes(db)
    db.write(root)
    (root / "maps").mkdir()
    (root / "maps" / "tiny.png").write_bytes(b"")  # the devkit checks it exists and reads it only for map masks
    if with_can:
        _can_messages(root, "scene-0061")
    return root


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return write_database(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def frames(dataroot):
    result = load_nuscenes_frames(NuScenesImportConfig(dataroot=dataroot, version=VERSION))
    return {f.token: f for f in result.frames}, result


def test_every_sample_of_the_split_scenes_is_a_frame(frames):
    by_token, result = frames
    assert len(by_token) == 18
    assert result.splits == {"train": ["scene-0061"], "val": ["scene-0103"]}
    assert result.stats["frames_with_full_future"] == 4 + 2  # samples with 6 samples after them
    assert result.stats["frames_with_can_bus"] == 10


def test_straight_driving_in_the_lidar_frame(frames):
    frame = frames[0]["scene-0061-s3"]
    np.testing.assert_allclose(frame.ego.history, [[0, -20], [0, -15], [0, -10], [0, -5], [0, 0]], atol=1e-9)
    np.testing.assert_allclose(frame.truth.future, [[0, 5 * j] for j in range(1, 7)], atol=1e-9)
    assert frame.truth.future_mask.all() and frame.command is Command.FORWARD
    np.testing.assert_allclose(frame.ego.velocity, [0, 10], atol=1e-9)
    assert frame.ego.yaw_rate == pytest.approx(0, abs=1e-9)
    assert (frame.ego.length, frame.ego.width) == (4.084, 1.85)
    assert frame.scene_id == "scene-0061" and frame.observation.timestamp == pytest.approx(1e-6 * (T0 + 1_500_000))

    names = list(frame.objects.categories)
    assert sorted(names) == ["human.pedestrian.adult", "vehicle.car"]
    car, ped = names.index("vehicle.car"), names.index("human.pedestrian.adult")
    boxes = frame.objects.boxes
    # 10 m ahead of the ego pose is 10 - 0.943 m ahead of the LiDAR; 0.9 m up is 0.94 m below it.
    np.testing.assert_allclose(boxes[car], [0, 10 - LIDAR_OFFSET, 0.9 - 1.84, 4.5, 1.9, 1.6, math.pi / 2], atol=1e-9)
    np.testing.assert_allclose(frame.objects.velocities[car], [0, 10], atol=1e-9)
    # The car is annotated up to sample 7: 4 of its 6 future steps are known.
    np.testing.assert_allclose(
        frame.truth.object_future[car, :4], [[0, 10 - LIDAR_OFFSET + 5 * j] for j in range(1, 5)], atol=1e-9
    )
    assert frame.truth.object_future_mask[car].tolist() == [True] * 4 + [False] * 2
    # The pedestrian stands 3 m to the right, facing east (the LiDAR frame's +x): yaw 0.
    np.testing.assert_allclose(boxes[ped, [0, 1, 6]], [3, 220 - 215 - LIDAR_OFFSET, 0], atol=1e-9)
    np.testing.assert_allclose(frame.objects.velocities[ped], [0, 0], atol=1e-9)
    np.testing.assert_allclose(frame.truth.object_future[ped], [[3, 5 - LIDAR_OFFSET]] * 6, atol=1e-9)


def test_can_bus_fields(frames):
    frame = frames[0]["scene-0061-s3"]
    # Sample 3 is at 1.5 s; the nearest message (every 0.1 s, 20 ms early) is number 15.
    assert frame.ego.can_speed == pytest.approx(10.15)
    np.testing.assert_allclose(frame.ego.acceleration, [-0.1, 0.5])  # vehicle (forward, left) -> (right, forward)
    assert frame.ego.steering_curvature == pytest.approx(2 * 0.1 / 2.588)
    turning = frames[0]["scene-0103-s2"]  # scene B has no CAN messages
    assert turning.ego.can_speed is None and turning.ego.steering_curvature is None
    np.testing.assert_allclose(turning.ego.acceleration, [0, 0])


def test_scene_start_and_end(frames):
    first = frames[0]["scene-0061-s0"]
    # No earlier sample: history extrapolated from the step to the next sample; velocity over it.
    np.testing.assert_allclose(first.ego.history, [[0, -20], [0, -15], [0, -10], [0, -5], [0, 0]], atol=1e-9)
    np.testing.assert_allclose(first.ego.velocity, [0, 10], atol=1e-9)
    late = frames[0]["scene-0061-s8"]
    assert late.truth.future_mask.tolist() == [True] + [False] * 5
    np.testing.assert_allclose(late.truth.future, [[0, 5]] * 6, atol=1e-9)  # padded with the last pose
    assert late.command is Command.FORWARD


def test_left_turn(frames):
    start = frames[0]["scene-0103-s0"]
    times = 0.5 * np.arange(1, 7)
    # Heading east from (0, -50) on a circle turning left: forward R sin(wt), left R (1 - cos(wt)).
    expected = np.column_stack([-RADIUS * (1 - np.cos(OMEGA * times)), RADIUS * np.sin(OMEGA * times)])
    np.testing.assert_allclose(start.truth.future, expected, atol=1e-9)
    assert start.command is Command.LEFT
    assert start.ego.yaw_rate == pytest.approx(OMEGA)
    later = frames[0]["scene-0103-s1"]
    step = OMEGA * 0.5  # heading turned since the previous sample: the chord points right of it
    np.testing.assert_allclose(
        later.ego.velocity, [RADIUS * (1 - math.cos(step)) / 0.5, RADIUS * math.sin(step) / 0.5], atol=1e-9
    )
    # The cone: annotated once, so no velocity and no future; seen from (0, -50) heading east.
    cone = start.objects
    assert cone.categories == ("movable_object.trafficcone",)
    np.testing.assert_allclose(cone.boxes[0, :2], [-5, 20], atol=1e-9)
    np.testing.assert_allclose(cone.velocities[0], [0, 0])
    assert not start.truth.object_future_mask.any()


def test_cli_writes_dataset_and_gptdriver_cache(tmp_path, dataroot, capsys):
    out, cache = tmp_path / "ds", tmp_path / "cache"
    args = ["import", "nuscenes", "--dataroot", str(dataroot), "--version", VERSION, "--out", str(out)]
    assert main([*args, "--cache-out", str(cache)]) == 0
    assert "wrote 18 frames of 2 scenes" in " ".join(capsys.readouterr().out.split())
    dataset = load_dataset(out)
    assert dataset.splits == {"train": ["scene-0061"], "val": ["scene-0103"]}
    assert len(dataset.split("val")) == 8

    entries = pickle.loads((cache / "cached_nuscenes_info.pkl").read_bytes())
    split = json.loads((cache / "split.json").read_text())
    assert sorted(split["train"]) == sorted(f"scene-0061-s{k}" for k in range(10))
    assert sorted(split["val"]) == sorted(f"scene-0103-s{k}" for k in range(8))
    entry = entries["scene-0061-s3"]
    np.testing.assert_allclose(entry["gt_ego_fut_trajs"][1], [0, 5], atol=1e-5)
    np.testing.assert_array_equal(entry["gt_ego_fut_cmd"], [0, 0, 1])
    car = list(entry["gt_names"]).index("vehicle.car")
    # VAD's stored yaw for a vehicle heading along +y is -(pi/2) - pi/2 = -pi; sizes are w, l, h.
    np.testing.assert_allclose(entry["gt_boxes"][car, 3:6], [1.9, 4.5, 1.6])
    assert abs(abs(entry["gt_boxes"][car, 6]) - math.pi) < 1e-5
    back = frame_from_cache_entry("scene-0061-s3", entry)
    original = dataset.frames[[f.token for f in dataset.frames].index("scene-0061-s3")]
    np.testing.assert_allclose(back.objects.boxes, original.objects.boxes, atol=1e-4)
    np.testing.assert_allclose(
        back.truth.object_future[original.truth.object_future_mask],
        original.truth.object_future[original.truth.object_future_mask],
        atol=1e-4,
    )

    assert main([*args]) == 1
    assert "already exists" in capsys.readouterr().err


def test_without_can_bus_expansion(tmp_path):
    root = write_database(tmp_path / "nocan", with_can=False)
    result = load_nuscenes_frames(NuScenesImportConfig(dataroot=root, version=VERSION))
    assert result.stats["frames_with_can_bus"] == 0 and result.stats["can_bus"] is None
    assert all(f.ego.can_speed is None for f in result.frames)


def _cli_error(args, capsys) -> str:
    assert main(["import", "nuscenes", *map(str, args)]) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    return " ".join(captured.err.split())


def test_bad_inputs_are_clear_errors(tmp_path, dataroot, capsys):
    out = ["--out", tmp_path / "ds"]
    assert "no such nuScenes directory" in _cli_error(["--dataroot", tmp_path / "nope", *out], capsys)
    assert "holds versions ['v1.0-mini']" in _cli_error(
        ["--dataroot", dataroot, "--version", "v1.0-trainval", *out], capsys
    )
    assert "unknown nuScenes version" in _cli_error(["--dataroot", dataroot, "--version", "v2", *out], capsys)
    assert "which the nuScenes import does not give" in _cli_error(
        ["--dataroot", dataroot, "--prediction", "constant-deceleration", *out], capsys
    )
    broken = write_database(tmp_path / "broken")
    (broken / VERSION / "sample.json").write_text("[{")
    assert "cannot load the nuScenes tables" in _cli_error(["--dataroot", broken, *out], capsys)
    (broken / VERSION / "sample.json").unlink()
    assert "cannot load the nuScenes tables" in _cli_error(["--dataroot", broken, *out], capsys)
    assert not (tmp_path / "ds").exists()
