"""gptdriver import nuscenes --maps against the real nuscenes-devkit, on a tiny map expansion the test writes.

The map (boston-seaport, global x east, y north) is one junction at (100, 260): the lane
``lane-north`` runs north along x = 100 from y = 150 into it, and three lane connectors leave it,
straight on (to ``lane-north-2``), a left turn of radius 10 m (to ``lane-west``) and a right turn
(to ``lane-east``, which ends 40 m later with no successor). ``lane-south`` is the oncoming lane
4 m to the west. Four records are bad: a lane with no arcline path, one of zero length, one whose
polygon has two nodes, and a link to a lane the map does not have. Every lane is 4 m wide.

Run in the nuScenes environment: bash .ci/nuscenes-tests
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely

pytestmark = pytest.mark.nuscenes
pytest.importorskip("nuscenes", reason="needs the [nuscenes] extra: run bash .ci/nuscenes-tests")

from gptdriver.cli import main  # noqa: E402
from gptdriver.dataset import load_dataset  # noqa: E402
from gptdriver.frames.types import Command  # noqa: E402
from gptdriver.sources.nuscenes import NuScenesImportConfig, load_nuscenes_frames  # noqa: E402
from test_nuscenes_import import VERSION, add_scene, write_database  # noqa: E402

LOCATION = "boston-seaport"
WIDTH = 4.0
TURN_RADIUS = 10.0
BAD_RECORDS = 4  # lane-bad-empty, lane-bad-zero, lane-bad-polygon and the missing lane-west-2
LIDAR_Y = 215.943  # scene-0061-s3: the ego pose at y = 215 and the LiDAR 0.943 m ahead of it
LIST_LAYERS = (
    "polygon",
    "line",
    "node",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)


class _MapExpansion:
    """The tables NuScenesMap loads, with lanes and lane connectors added as arcline paths."""

    def __init__(self):
        self.json = {
            "version": "1.3",
            "canvas_edge": [2979.5, 2118.1],
            **{layer: [] for layer in LIST_LAYERS},
            "arcline_path_3": {},
            "connectivity": {},
        }

    def _polygon(self, token: str, outline) -> str:
        nodes = []
        for i, (x, y) in enumerate(outline):
            nodes.append(f"{token}-n{i}")
            self.json["node"].append({"token": nodes[-1], "x": float(x), "y": float(y)})
        self.json["polygon"].append({"token": token, "exterior_node_tokens": nodes, "holes": []})
        return token

    def add(self, token: str, layer: str, paths: list[dict], outline, outgoing: list[str]) -> None:
        record = {"token": token, "polygon_token": self._polygon(f"{token}-polygon", outline)}
        if layer == "lane":
            record |= {"lane_type": "CAR", "left_lane_divider_segments": [], "right_lane_divider_segments": []}
        self.json[layer].append(record)
        self.json["arcline_path_3"][token] = paths
        self.json["connectivity"][token] = {"incoming": [], "outgoing": outgoing}

    def straight(self, token, start, heading, length, outgoing, layer="lane") -> None:
        start, along = np.asarray(start, float), np.array([math.cos(heading), math.sin(heading)])
        end, left = start + length * along, np.array([-along[1], along[0]]) * WIDTH / 2
        path = {
            "start_pose": [*start, heading],
            "end_pose": [*end, heading],
            "shape": "LSR",
            "radius": 999.0,
            "segment_length": [0.0, length, 0.0],
        }
        self.add(token, layer, [path], [start + left, end + left, end - left, start - left], outgoing)

    def turn(self, token, start, heading, side, outgoing) -> None:
        """A quarter circle of radius 10 m, to the left (side +1) or the right (-1)."""
        start = np.asarray(start, float)
        centre = start + side * TURN_RADIUS * np.array([-math.sin(heading), math.cos(heading)])
        first = math.atan2(*(start - centre)[::-1])
        angles = first + side * np.linspace(0.0, math.pi / 2, 17)
        ring = np.column_stack([np.cos(angles), np.sin(angles)])
        outline = np.concatenate(
            [centre + (TURN_RADIUS + WIDTH / 2) * ring, centre + (TURN_RADIUS - WIDTH / 2) * ring[::-1]]
        )
        end = centre + TURN_RADIUS * ring[-1]
        path = {
            "start_pose": [*start, heading],
            "end_pose": [*end, heading + side * math.pi / 2],
            "shape": "LSL" if side > 0 else "RSR",
            "radius": TURN_RADIUS,
            "segment_length": [TURN_RADIUS * math.pi / 2, 0.0, 0.0],
        }
        self.add(token, "lane_connector", [path], outline, outgoing)


def write_map_expansion(root: Path) -> Path:
    north, west, east, south = math.pi / 2, math.pi, 0.0, -math.pi / 2
    expansion = _MapExpansion()
    expansion.straight("lane-north", (100, 150), north, 110, ["conn-straight", "conn-left", "conn-right"])
    expansion.straight("conn-straight", (100, 260), north, 20, ["lane-north-2"], layer="lane_connector")
    expansion.straight("lane-north-2", (100, 280), north, 100, [])
    expansion.turn("conn-left", (100, 260), north, +1, ["lane-west"])
    expansion.straight("lane-west", (90, 270), west, 90, ["lane-west-2"])  # lane-west-2 is not in the map
    expansion.turn("conn-right", (100, 260), north, -1, ["lane-east"])
    expansion.straight("lane-east", (110, 270), east, 40, [])
    expansion.straight("lane-south", (96, 260), south, 110, [])
    expansion.straight("lane-bad-zero", (130, 200), north, 0.0, [])
    expansion.straight("lane-bad-empty", (140, 200), north, 10, [])
    expansion.json["arcline_path_3"]["lane-bad-empty"] = []
    expansion.straight("lane-bad-polygon", (150, 200), north, 10, [])
    polygon = next(p for p in expansion.json["polygon"] if p["token"] == "lane-bad-polygon-polygon")
    polygon["exterior_node_tokens"] = polygon["exterior_node_tokens"][:2]
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(expansion.json))
    return path


def _through_the_junction(side: int) -> list[tuple[float, float, float]]:
    """Ego poses (x, y, yaw) every 5 m from (100, 243) north: 17 m to the junction, then the turn."""
    poses = []
    for k in range(8):
        s = 5.0 * k
        if s <= 17:
            poses.append((100.0, 243.0 + s, math.pi / 2))
            continue
        angle = min((s - 17) / TURN_RADIUS, math.pi / 2)
        beyond = s - 17 - TURN_RADIUS * angle
        centre_x = 100 - side * TURN_RADIUS
        x = centre_x + side * TURN_RADIUS * math.cos(angle) - side * beyond
        poses.append((x, 260 + TURN_RADIUS * math.sin(angle), math.pi / 2 + side * angle))
    return poses


def _turning_scenes(db) -> None:
    """scene-0553 turns left at the junction, scene-0655 right (mini_train; the LiDAR at the ego pose)."""
    add_scene(db, "scene-0553", "log-b", "cs-b", _through_the_junction(+1), [])
    add_scene(db, "scene-0655", "log-b", "cs-b", _through_the_junction(-1), [])


def write_map_database(root: Path) -> Path:
    write_database(root, more_scenes=_turning_scenes)
    write_map_expansion(root)
    return root


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory) -> Path:
    return write_map_database(tmp_path_factory.mktemp("nuscenes-maps"))


@pytest.fixture(scope="module")
def frames(dataroot):
    result = load_nuscenes_frames(NuScenesImportConfig(dataroot=dataroot, version=VERSION, maps=True))
    return {f.token: f for f in result.frames}, result


def test_lanes_in_the_ego_frame(frames):
    frame = frames[0]["scene-0061-s3"]  # heading north on lane-north, the LiDAR at (100, 215.943)
    road_map = frame.observation.road_map
    assert frame.command is Command.FORWARD
    ids = {lane.lane_id for lane in road_map.lanes}
    assert ids == {"lane-north", "conn-straight", "lane-north-2", "conn-left", "lane-west", "conn-right", "lane-east",
                   "lane-south"}  # fmt: skip
    north = road_map.lane("lane-north")
    np.testing.assert_allclose(north.centreline, [[0, 150 - LIDAR_Y], [0, 260 - LIDAR_Y]], atol=1e-6)
    assert north.successors == ("conn-straight", "conn-left", "conn-right")
    # The oncoming lane lies 4 m to the left (x < 0) and runs towards the ego (y decreasing).
    np.testing.assert_allclose(
        road_map.lane("lane-south").centreline, [[-4, 260 - LIDAR_Y], [-4, 150 - LIDAR_Y]], atol=1e-6
    )
    left, right = road_map.lane("conn-left").centreline, road_map.lane("conn-right").centreline
    np.testing.assert_allclose(left[[0, -1]], [[0, 260 - LIDAR_Y], [-10, 270 - LIDAR_Y]], atol=1e-6)
    np.testing.assert_allclose(right[[0, -1]], [[0, 260 - LIDAR_Y], [10, 270 - LIDAR_Y]], atol=1e-6)
    assert len(left) > 4  # the arc keeps its shape
    # On the arc, every point lies 10 m from the turn's centre.
    np.testing.assert_allclose(np.hypot(left[:, 0] + 10, left[:, 1] - (260 - LIDAR_Y)), 10, atol=0.05)
    # lane-west runs 90 m from (90, 270) to (0, 270); cropped to 100 m round the ego, its far end is gone.
    west = road_map.lane("lane-west").centreline
    np.testing.assert_allclose(west[0], [-10, 270 - LIDAR_Y], atol=1e-6)
    assert -100 < west[-1, 0] < -80 and np.hypot(*west[-2]) <= 100
    # Width: the polygon's area over the centreline's length.
    assert north.width == pytest.approx(WIDTH)
    assert road_map.lane("conn-left").width == pytest.approx(WIDTH, abs=0.02)
    assert road_map.route == ("lane-north", "conn-straight", "lane-north-2") and not road_map.route_dead_end
    assert road_map.skipped_lanes == BAD_RECORDS


def test_the_route_follows_the_command(frames):
    by_token = frames[0]
    left, right = by_token["scene-0553-s0"], by_token["scene-0655-s0"]
    assert left.command is Command.LEFT and right.command is Command.RIGHT
    assert left.observation.road_map.route == ("lane-north", "conn-left", "lane-west")
    assert not left.observation.road_map.route_dead_end
    # lane-east ends 73 m ahead with no successor: the route is recorded as a dead end.
    assert right.observation.road_map.route == ("lane-north", "conn-right", "lane-east")
    assert right.observation.road_map.route_dead_end
    # 3 m into the junction the ego is on the left connector, not on the straight one 0.45 m away.
    inside = by_token["scene-0553-s4"]
    assert inside.observation.road_map.route[:2] == ("conn-left", "lane-west")
    # Turned 0.3 rad left, the ego sits on the connector's centreline, which runs straight ahead (+y).
    arc = shapely.LineString(inside.observation.road_map.lane("conn-left").centreline)
    assert arc.distance(shapely.Point(0, 0)) < 0.06
    along = arc.project(shapely.Point(0, 0))
    dx, dy = np.subtract(arc.interpolate(along + 0.5).coords[0], arc.interpolate(along - 0.5).coords[0])
    assert abs(math.atan2(dx, dy)) < math.radians(3)
    # The map holds only the static road and the command: the two scenes start at the same pose and
    # differ in their futures (the command), and their lanes are the same; only the route differs.
    for one, other in zip(left.observation.road_map.lanes, right.observation.road_map.lanes, strict=True):
        assert one.lane_id == other.lane_id and one.successors == other.successors
        np.testing.assert_array_equal(one.centreline, other.centreline)


def test_frames_far_from_every_lane_have_an_empty_map(frames, dataroot):
    turning = frames[0]["scene-0103-s2"]  # on a circle round (0, 0), more than 100 m from the junction
    road_map = turning.observation.road_map
    assert road_map is not None and road_map.lanes == () and road_map.route == ()
    # The lane with a broken polygon cannot be placed, so every scene of the city counts it.
    assert road_map.skipped_lanes == 1
    stats = frames[1].stats
    assert stats["frames_with_map"] == stats["frames"] == 34
    assert stats["maps"] == {LOCATION: str(dataroot / "maps" / "expansion" / f"{LOCATION}.json")}


def test_cli_import_with_maps_and_info(tmp_path, dataroot, capsys):
    out = tmp_path / "ds"
    args = ["import", "nuscenes", "--dataroot", str(dataroot), "--version", VERSION, "--out", str(out), "--maps"]
    assert main(args) == 0
    assert "34 with a map" in " ".join(capsys.readouterr().out.split())
    dataset = load_dataset(out)
    stored = {f.token: f for f in dataset.frames}["scene-0655-s0"].observation.road_map
    assert stored.route == ("lane-north", "conn-right", "lane-east") and stored.route_dead_end
    np.testing.assert_allclose(
        stored.lane("lane-east").centreline[-1], [50, 27], atol=1e-6
    )  # (150, 270) from (100, 243)
    assert main(["info", str(out)]) == 0
    printed = " ".join(capsys.readouterr().out.split())
    # 26 frames (scenes 0061, 0553, 0655) see the 4 bad records; the 8 of scene-0103 the broken polygon.
    assert f"map: 34 of 34 frames have one; {26 * BAD_RECORDS + 8} lanes skipped for bad geometry" in printed
    # Every frame of scene-0655 (lane-east ends 73 m ahead) and the last 3 of scene-0553 (lane-west's
    # successor is not in the map, less than 100 m ahead) end at a lane without successor.
    assert f"{8 + 3} routes end at a lane without successor" in printed


def test_without_maps_nothing_changes(tmp_path, dataroot, capsys):
    result = load_nuscenes_frames(NuScenesImportConfig(dataroot=dataroot, version=VERSION))
    assert all(f.observation.road_map is None for f in result.frames)
    assert result.stats["maps"] is None and result.stats["frames_with_map"] == 0
    out = tmp_path / "ds"
    assert main(["import", "nuscenes", "--dataroot", str(dataroot), "--version", VERSION, "--out", str(out)]) == 0
    assert "with a map" not in capsys.readouterr().out
    assert main(["info", str(out)]) == 0
    assert "imported without --maps" in " ".join(capsys.readouterr().out.split())


def _cli_error(args, capsys) -> str:
    assert main(["import", "nuscenes", "--version", VERSION, "--maps", *map(str, args)]) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    return " ".join(captured.err.split())


def test_a_missing_or_broken_map_expansion_is_a_clear_error(tmp_path, capsys):
    root = write_database(tmp_path / "nomap")
    out = tmp_path / "ds"
    message = _cli_error(["--dataroot", root, "--out", out], capsys)
    assert f"{root}/maps/expansion/{LOCATION}.json: no such file" in message
    path = write_map_expansion(root)
    path.write_text('{"version": "1.3", "canvas_edge": [1, 1]}')  # no tables
    message = _cli_error(["--dataroot", root, "--out", out], capsys)
    assert f"{path}: cannot load the map expansion (KeyError" in message
    path.write_text("{")
    assert f"{path}: cannot load the map expansion" in _cli_error(["--dataroot", root, "--out", out], capsys)
    assert not out.exists()
