"""gptdriver import commonroad: hand-made scenarios written with commonroad-io, and real NGSIM files."""

from __future__ import annotations

import gzip
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Command
from gptdriver.sources.commonroad import CommonRoadImportConfig, load_commonroad_frames, read_scenario
from gptdriver.sources.commonroad.importer import split_groups

NGSIM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ngsim" / "us101"
needs_ngsim = pytest.mark.skipif(
    not NGSIM.is_dir(), reason=f"NGSIM data not found at {NGSIM} (shared/ beside the repo)"
)

DT = 0.1
STEPS = 61  # 6 s: frames at 2 s, 2.5 s and 3 s
LANE_CHANGE_START, LANE_CHANGE_END = 2.5, 4.5
LATERAL_SPEED = 3.5 / (LANE_CHANGE_END - LANE_CHANGE_START)  # B moves 3.5 m left in 2 s


def _straight_north(t):
    """Vehicle A: x = 0, y = 10 t, heading north."""
    return 0.0, 10.0 * t, math.pi / 2, 10.0


def _lane_change(t):
    """Vehicle B: starts 3.5 m right of A and 20 m ahead at 12 m/s, moves into A's lane from 2.5 s to 4.5 s."""
    if t < LANE_CHANGE_START:
        return 3.5, 20.0 + 12.0 * t, math.pi / 2, 12.0
    if t < LANE_CHANGE_END:
        x = 3.5 - LATERAL_SPEED * (t - LANE_CHANGE_START)
        return x, 20.0 + 12.0 * t, math.atan2(12.0, -LATERAL_SPEED), math.hypot(12.0, LATERAL_SPEED)
    return 0.0, 20.0 + 12.0 * t, math.pi / 2, 12.0


def _west_wrapped(t, step):
    """Vehicle C: drives west far away; its heading is stored alternately as +pi and -pi (the same direction)."""
    return 60.0 - 8.0 * t, -40.0, math.pi if step % 2 == 0 else -math.pi, 8.0


VEHICLES = {1: (_straight_north, 4.0, 2.0), 2: (_lane_change, 4.5, 1.8), 3: (_west_wrapped, 4.0, 2.0)}


def write_scenario(
    path: Path,
    map_id: int = 7,
    configuration: int = 1,
    shift=(0.0, 0.0),
    drop_steps: int = 0,
    steps: int = STEPS,
    vehicles=VEHICLES,
    without_trajectory: bool = False,
    lanelets=(),
) -> Path:
    """Write a CommonRoad 2020a XML scenario; ``shift`` moves the world, ``drop_steps`` starts it later,
    ``lanelets`` (commonroad-io Lanelets) make its lanelet network."""
    logging.getLogger("commonroad").setLevel(logging.ERROR)
    from commonroad.common.common_scenario import Location, ScenarioID
    from commonroad.common.file_writer import CommonRoadFileWriter
    from commonroad.common.util import FileFormat
    from commonroad.common.writer.file_writer_interface import OverwriteExistingFile
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, Tag
    from commonroad.scenario.state import ExtendedPMState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    scenario = Scenario(
        dt=DT,
        scenario_id=ScenarioID(
            country_id="ZAM",
            map_name="Test",
            map_id=map_id,
            configuration_id=configuration,
            obstacle_behavior="T",
            prediction_id=1,
        ),
    )
    for lanelet in lanelets:
        scenario.add_objects(lanelet)
    for vehicle_id, (motion, length, width) in vehicles.items():
        states = []
        for step in range(steps - drop_steps):
            original = step + drop_steps
            x, y, heading, speed = motion(original * DT, original) if motion is _west_wrapped else motion(original * DT)
            position = np.array([x + shift[0], y + shift[1]])
            if step == 0:
                states.append(
                    InitialState(
                        time_step=0,
                        position=position,
                        orientation=heading,
                        velocity=speed,
                        acceleration=0.0,
                        yaw_rate=0.0,
                        slip_angle=0.0,
                    )
                )
            else:
                states.append(
                    ExtendedPMState(
                        time_step=step, position=position, orientation=heading, velocity=speed, acceleration=0.0
                    )
                )
        shape = RectObstacleShape(width=width, length=length)
        prediction = None if without_trajectory else TrajectoryPrediction(Trajectory(1, states[1:]), shape)
        scenario.add_objects(DynamicObstacle(vehicle_id, ObstacleType.CAR, shape, states[0], prediction))
    writer = CommonRoadFileWriter(
        scenario,
        PlanningProblemSet(),
        author="gptdriver tests",
        affiliation="",
        source="hand-made",
        tags={Tag.HIGHWAY},
        location=Location(),
        decimal_precision=8,
        file_format=FileFormat.XML,
    )
    writer.write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    return path


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("commonroad") / "ZAM_Test-7_1_T-1.xml")


def _config(**changes) -> CommonRoadImportConfig:
    return CommonRoadImportConfig(workers=1, **changes)


def _by_token(frames):
    return {f.token: f for f in frames}


def test_reader_keeps_tracks_on_the_time_grid_and_unwraps_headings(scenario_file):
    scenario = read_scenario(scenario_file)
    assert scenario.map_id == "ZAM_Test-7" and scenario.scenario_id == "ZAM_Test-7_1_T-1"
    assert scenario.dt == pytest.approx(DT)
    assert list(scenario.vehicle_ids) == [1, 2, 3]
    assert scenario.positions.shape == (3, STEPS, 2) and scenario.present.all()
    np.testing.assert_allclose(scenario.positions[0, 20], [0.0, 20.0])
    # +pi / -pi alternate in the file; unwrapped they are one constant heading.
    assert np.ptp(scenario.headings[2]) == pytest.approx(0.0, abs=1e-6)


def test_every_vehicle_is_an_ego_every_half_second(scenario_file):
    result = load_commonroad_frames([scenario_file], _config())
    tokens = sorted(f.token for f in result.frames)
    expected = sorted(f"ZAM_Test-7_1_T-1/{v}/{s}" for v in (1, 2, 3) for s in (20, 25, 30))
    assert tokens == expected
    assert {f.scene_id for f in result.frames} == {"ZAM_Test-7/1", "ZAM_Test-7/2", "ZAM_Test-7/3"}
    assert result.stats["duplicate_frames_removed"] == 0


def test_straight_ego_sees_the_lane_changer_in_its_frame(scenario_file):
    frame = _by_token(load_commonroad_frames([scenario_file], _config()).frames)["ZAM_Test-7_1_T-1/1/20"]
    # A at t = 2 s: (0, 20) heading north; its frame is x east, y north.
    np.testing.assert_allclose(frame.ego.history, [[0, -20], [0, -15], [0, -10], [0, -5], [0, 0]], atol=1e-6)
    np.testing.assert_allclose(frame.truth.future, [[0, 5 * k] for k in range(1, 7)], atol=1e-6)
    np.testing.assert_allclose(frame.ego.velocity, [0, 10], atol=1e-6)
    np.testing.assert_allclose(frame.ego.acceleration, [0, 0], atol=1e-6)
    assert frame.ego.yaw_rate == pytest.approx(0, abs=1e-6)
    assert frame.ego.can_speed == pytest.approx(10) and frame.ego.steering_curvature is None
    assert (frame.ego.length, frame.ego.width) == (4.0, 2.0)
    assert frame.command is Command.FORWARD
    # Only B is within 50 m (C is 53 m away or more at every frame time).
    assert frame.objects.categories == ("car",)
    box = frame.objects.boxes[0]
    np.testing.assert_allclose(box[[0, 1, 3, 4, 6]], [3.5, 24.0, 4.5, 1.8, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(frame.objects.velocities[0], [0, 12], atol=1e-6)
    # B's recorded future: 12 m/s north, sliding 1.75 m/s west from t = 2.5 s until it is in A's lane.
    np.testing.assert_allclose(
        frame.truth.object_future[0],
        [[3.5, 30], [2.625, 36], [1.75, 42], [0.875, 48], [0, 54], [0, 60]],
        atol=1e-6,
    )
    assert frame.truth.object_future_mask.all()
    lane_change_yaw = math.atan2(12, -LATERAL_SPEED)  # world heading = ego-frame yaw for a north-facing ego
    np.testing.assert_allclose(frame.truth.object_future_yaw[0, 1:4], lane_change_yaw, atol=1e-6)


def test_lane_changer_as_ego_gets_left_command_and_turn_kinematics(scenario_file):
    frames = _by_token(load_commonroad_frames([scenario_file], _config()).frames)
    before = frames["ZAM_Test-7_1_T-1/2/20"]
    # B at t = 2 s, (3.5, 44) heading north: it ends 3.5 m to its left.
    np.testing.assert_allclose(
        before.truth.future,
        [[0, 6], [-0.875, 12], [-1.75, 18], [-2.625, 24], [-3.5, 30], [-3.5, 36]],
        atol=1e-6,
    )
    assert before.command is Command.LEFT
    np.testing.assert_allclose(before.objects.boxes[0, :2], [-3.5, -24], atol=1e-6)  # A, behind and left

    turning = frames["ZAM_Test-7_1_T-1/2/25"]  # t = 2.5 s: heading just turned left
    turn = math.atan2(12, -LATERAL_SPEED) - math.pi / 2
    speed = math.hypot(12, LATERAL_SPEED)
    assert turning.ego.yaw_rate == pytest.approx(turn / 0.5)
    np.testing.assert_allclose(turning.ego.acceleration, [-speed * turn / 0.5, (speed - 12) / 0.5], atol=1e-6)
    assert turning.ego.can_speed == pytest.approx(speed)
    # Velocity from the last 0.5 s of displacement (6 m north), seen in the turned frame.
    np.testing.assert_allclose(turning.ego.velocity, [12 * math.sin(turn), 12 * math.cos(turn)], atol=1e-6)


def test_wrapped_headings_are_unwrapped_before_differencing(scenario_file):
    frames = [f for f in load_commonroad_frames([scenario_file], _config()).frames if f.scene_id == "ZAM_Test-7/3"]
    assert len(frames) == 3
    for frame in frames:
        assert frame.ego.yaw_rate == pytest.approx(0, abs=1e-6)
        np.testing.assert_allclose(frame.ego.velocity, [0, 8], atol=1e-6)
        np.testing.assert_allclose(frame.truth.future[-1], [0, 24], atol=1e-6)
        assert len(frame.objects) == 0


def test_identical_and_shifted_copies_give_each_moment_once(tmp_path, scenario_file):
    same_map = write_scenario(tmp_path / "ZAM_Test-7_3_T-1.xml.gz.tmp", configuration=3)
    gz = tmp_path / "ZAM_Test-7_3_T-1.xml.gz"
    gz.write_bytes(gzip.compress(same_map.read_bytes()))
    same_map.unlink()
    # Another crop of the same traffic: moved 100 m east and 50 m north, starting 0.2 s later.
    shifted = write_scenario(tmp_path / "ZAM_Test-8_1_T-1.xml", map_id=8, shift=(100.0, 50.0), drop_steps=2)
    alone = load_commonroad_frames([scenario_file], _config())
    together = load_commonroad_frames([scenario_file, gz, shifted], _config())
    assert sorted(f.token for f in together.frames) == sorted(f.token for f in alone.frames)
    assert together.stats["distinct_vehicles"] == 3
    assert together.stats["duplicate_frames_removed"] == together.stats["candidate_frames"] - 9
    # Maps that share vehicles form one recording group and so one split.
    assert together.stats["recording_groups"] == 1


def test_unrelated_traffic_is_not_merged(tmp_path, scenario_file):
    # A second map with A moving at another speed: a different vehicle.
    other = {1: (lambda t: (0.0, 9.0 * t, math.pi / 2, 9.0), 4.0, 2.0)}
    other_file = write_scenario(tmp_path / "ZAM_Test-9_1_T-1.xml", map_id=9, vehicles=other)
    result = load_commonroad_frames([scenario_file, other_file], _config(val_fraction=0.2))
    assert len(result.frames) == 12 and result.stats["distinct_vehicles"] == 4
    assert result.stats["recording_groups"] == 2
    assert set(result.splits["val"]) in ({"ZAM_Test-9/1"}, {"ZAM_Test-7/1", "ZAM_Test-7/2", "ZAM_Test-7/3"})


def test_min_speed_skips_slow_egos(scenario_file):
    result = load_commonroad_frames([scenario_file], _config(min_speed=9.0))
    assert {f.scene_id for f in result.frames} == {"ZAM_Test-7/1", "ZAM_Test-7/2"}
    assert result.stats["slower_than_min_speed"] == 3


def test_predictions_are_seeded_and_differ_from_the_truth(scenario_file):
    first = load_commonroad_frames([scenario_file], _config(seed=3)).frames
    again = load_commonroad_frames([scenario_file], _config(seed=3)).frames
    other = load_commonroad_frames([scenario_file], _config(seed=4)).frames
    a, b, c = (_by_token(x)["ZAM_Test-7_1_T-1/1/20"] for x in (first, again, other))
    np.testing.assert_array_equal(a.objects.predicted_future, b.objects.predicted_future)
    assert not np.array_equal(a.objects.predicted_future, c.objects.predicted_future)
    assert not np.array_equal(a.objects.predicted_future, a.truth.object_future)
    cv = _by_token(load_commonroad_frames([scenario_file], _config(prediction="constant-velocity")).frames)
    np.testing.assert_allclose(cv["ZAM_Test-7_1_T-1/1/20"].objects.predicted_future[0, -1], [3.5, 24 + 36], atol=1e-6)


def test_split_groups_fill_val_up_to_the_fraction():
    sizes = {"big": 60, "a": 10, "b": 15, "c": 15}
    splits = split_groups(sizes, val_fraction=0.3, seed=0)
    assert sorted(splits["train"] + splits["val"]) == sorted(sizes)
    assert 0 < sum(sizes[g] for g in splits["val"]) <= 30
    assert split_groups(sizes, 0.3, 0) == splits
    assert split_groups({"x": 5, "y": 50}, 0.05, 0)["val"] == ["x"]  # nothing fits: the smallest goes
    assert split_groups({"x": 5, "y": 50}, 0.0, 0)["val"] == []


def test_cli_writes_a_dataset_and_reports_counts(tmp_path, scenario_file, capsys):
    out = tmp_path / "ds"
    assert main(["import", "commonroad", str(scenario_file), "--out", str(out), "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 9 frames" in printed
    dataset = load_dataset(out)
    assert len(dataset.frames) == 9
    assert dataset.manifest["import"]["distinct_vehicles"] == 3
    assert sorted(dataset.splits["train"] + dataset.splits["val"]) == ["ZAM_Test-7/1", "ZAM_Test-7/2", "ZAM_Test-7/3"]
    assert main(["import", "commonroad", str(scenario_file), "--out", str(out), "--workers", "1"]) == 1
    assert "already exists" in capsys.readouterr().err


def _cli_error(args, capsys) -> str:
    assert main(["import", "commonroad", *map(str, args), "--workers", "1"]) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    return " ".join(captured.err.split())


def test_bad_inputs_are_clear_errors(tmp_path, capsys):
    out = ["--out", tmp_path / "ds"]
    assert "no such file or directory" in _cli_error([tmp_path / "missing.xml", *out], capsys)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    assert "not a CommonRoad file" in _cli_error([text, *out], capsys)
    foreign = tmp_path / "foreign.xml"
    foreign.write_text("<osm version='0.6'/>")
    assert "root element <osm>" in _cli_error([foreign, *out], capsys)
    broken = tmp_path / "broken.xml"
    broken.write_text("<commonRoad")
    assert "not a CommonRoad file" in _cli_error([broken, *out], capsys)
    fake_gz = tmp_path / "fake.xml.gz"
    fake_gz.write_text("not gzip")
    assert "not a valid gzip file" in _cli_error([fake_gz, *out], capsys)
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    assert "no CommonRoad files" in _cli_error([empty_dir, *out], capsys)
    short = write_scenario(tmp_path / "ZAM_Test-5_1_T-1.xml", steps=40)
    assert "no frames found" in _cli_error([short, *out], capsys)
    assert "--min-speed" in _cli_error([short, *out, "--min-speed", "-1"], capsys)
    assert "unknown prediction model" in _cli_error([short, *out, "--prediction", "oracle"], capsys)
    assert "needs the objects' recent motion, which the CommonRoad import does not give" in _cli_error(
        [short, *out, "--prediction", "constant-deceleration"], capsys
    )
    assert not (tmp_path / "ds").exists()


def test_set_based_files_give_no_frames_and_are_named(tmp_path, scenario_file, capsys):
    set_based = write_scenario(tmp_path / "ZAM_Test-7_1_S-1.xml", without_trajectory=True)
    assert "has recorded trajectories" in _cli_error([set_based, "--out", tmp_path / "none"], capsys)
    out = tmp_path / "ds"
    assert main(["import", "commonroad", str(set_based), str(scenario_file), "--out", str(out), "--workers", "1"]) == 0
    printed = " ".join(capsys.readouterr().out.split())
    assert "no trajectories (no frames) in 1 files: ZAM_Test-7_1_S-1.xml" in printed
    assert len(load_dataset(out).frames) == 9


def test_reader_rejects_a_missing_file(tmp_path):
    with pytest.raises(GptDriverError, match="no such file"):
        load_commonroad_frames([tmp_path / "nope"], _config())


@needs_ngsim
def test_real_ngsim_file_gives_plausible_frames():
    result = load_commonroad_frames([NGSIM / "USA_US101-10_1_T-1.xml.gz"], _config())
    frames = result.frames
    assert len(frames) == result.stats["candidate_frames"] > 100
    assert result.stats["duplicate_frames_removed"] == 0
    assert all(f.scene_id.startswith("USA_US101-10/") for f in frames)
    speeds = np.array([f.ego.can_speed for f in frames])
    forward = np.array([f.ego.velocity[1] for f in frames])
    assert np.median(np.abs(forward - speeds)) < 0.2  # displacement speed agrees with the recorded one
    # Traffic flows one way: objects are aligned with the ego and within the radius.
    yaws = np.concatenate([f.objects.boxes[:, 6] for f in frames])
    assert np.median(np.abs(yaws - math.pi / 2)) < 0.05
    assert max(np.hypot(*f.objects.boxes[:, :2].T).max() for f in frames if len(f.objects)) <= 50.0
    assert np.mean([len(f.objects) for f in frames]) > 5
    histories = np.array([f.ego.history for f in frames])
    assert (np.diff(histories[:, :, 1], axis=1) >= -0.5).all()  # egos do not drive backwards
    assert np.abs([f.truth.future[-1, 0] for f in frames]).max() < 10


@needs_ngsim
def test_real_files_of_one_map_hold_the_same_traffic():
    one = load_commonroad_frames([NGSIM / "USA_US101-10_1_T-1.xml.gz"], _config())
    two = load_commonroad_frames([NGSIM / "USA_US101-10_1_T-1.xml.gz", NGSIM / "USA_US101-10_3_T-1.xml.gz"], _config())
    assert sorted(f.token for f in two.frames) == sorted(f.token for f in one.frames)
    assert two.stats["duplicate_frames_removed"] == two.stats["candidate_frames"] - len(one.frames)
