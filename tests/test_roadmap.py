"""The map in a frame: the lane graph, cropping into the ego frame, the route by command, the
lane-following rollout, adjacent lanes, validation, and the dataset store's map columns."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely

from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.dataset.schema import MAP_COLUMNS
from gptdriver.errors import DatasetError, FrameError
from gptdriver.frames.lane_graph import LaneGraph, current_lane, road_map_at
from gptdriver.frames.roadmap import Lane, RoadMap, adjacent_lane_offsets, follow_route, route_rollout
from gptdriver.frames.types import FUTURE_TIMES, Command
from gptdriver.testing.factory import make_frame, straight_road_map


def _arc(centre, radius, start, stop, count=40):
    angles = np.linspace(start, stop, count)
    return np.column_stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)])


def _junction() -> LaneGraph:
    """An approach lane driving north (y-up world) to (0, 50), then left, straight or right."""
    return LaneGraph.build(
        [
            ("approach", np.array([[0.0, 0.0], [0.0, 50.0]]), 3.5, None),
            ("straight", np.array([[0.0, 50.0], [0.0, 120.0]]), 3.5, None),
            ("left", _arc((-10.0, 50.0), 10.0, 0.0, np.pi / 2), 3.5, None),  # ends heading west
            ("right", _arc((10.0, 50.0), 10.0, np.pi, np.pi / 2), 3.5, None),  # ends heading east
            ("far", np.array([[1000.0, 0.0], [1000.0, 50.0]]), 3.5, None),
        ]
    )


def test_successors_are_found_by_geometry():
    graph = _junction()
    assert set(graph.lanes["approach"].successors) == {"straight", "left", "right"}
    assert graph.lanes["straight"].successors == () and graph.skipped == 0


@pytest.mark.parametrize(
    "command, turn", [(Command.LEFT, "left"), (Command.RIGHT, "right"), (Command.FORWARD, "straight")]
)
def test_the_route_follows_the_command_at_a_junction(command, turn):
    road_map = road_map_at(_junction(), np.array([0.0, 10.0]), np.pi / 2, "approach", command)
    assert road_map.route == ("approach", turn)
    assert "far" not in {lane.lane_id for lane in road_map.lanes}  # beyond the map's radius
    # In the ego frame the approach runs straight ahead of the ego: x = 0, y from -10 to 40.
    np.testing.assert_allclose(road_map.lane("approach").centreline, [[0.0, -10.0], [0.0, 40.0]], atol=1e-9)
    end = road_map.lane(turn).centreline[-1]
    assert {"left": end[0] < -5, "right": end[0] > 5, "straight": abs(end[0]) < 1e-6}[turn]


@pytest.mark.parametrize(
    "command, turn", [(Command.LEFT, "left"), (Command.RIGHT, "right"), (Command.FORWARD, "straight")]
)
def test_on_the_connectors_shared_start_the_route_takes_the_commands_connector(command, turn):
    """Half a metre past the junction's entry all three connectors lie under the ego, and geometry
    alone names the nearest (straight); the route still turns as the command says. Ten metres on,
    the connectors have parted, and the ego stays on the one it is on."""
    graph = _junction()
    at_entry = np.array([0.0, 50.5])
    assert current_lane(graph, at_entry, np.pi / 2) == "straight"
    assert road_map_at(graph, at_entry, np.pi / 2, "straight", command).route[0] == turn
    assert road_map_at(graph, np.array([0.0, 60.0]), np.pi / 2, "straight", command).route[0] == "straight"
    assert road_map_at(graph, np.array([0.0, 10.0]), np.pi / 2, "approach", command).route[0] == "approach"


def test_a_route_needs_a_known_current_lane():
    assert road_map_at(_junction(), np.zeros(2), np.pi / 2, None, Command.FORWARD).route == ()
    assert road_map_at(_junction(), np.zeros(2), np.pi / 2, "nowhere", Command.FORWARD).route == ()


def test_a_route_ending_without_successor_is_a_dead_end():
    road_map = road_map_at(_junction(), np.array([0.0, 49.0]), np.pi / 2, "approach", Command.FORWARD)
    assert road_map.route == ("approach", "straight") and road_map.route_dead_end
    assert not road_map_at(_junction(), np.array([0.0, 0.0]), np.pi / 2, "approach", Command.FORWARD).route_dead_end


def test_bad_geometry_is_skipped_and_counted_never_raised():
    graph = LaneGraph.build(
        [
            ("good", np.array([[0.0, 0.0], [0.0, 10.0]]), 3.5, None),
            ("one-point", np.array([[0.0, 0.0]]), 3.5, None),
            ("zero-length", np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]), 3.5, None),
            ("nan", np.array([[0.0, 0.0], [np.nan, 1.0]]), 3.5, None),
            ("no-width", np.array([[0.0, 0.0], [0.0, 5.0]]), 0.0, None),
            ("not-numbers", [["a", "b"]], 3.5, None),
        ]
    )
    assert list(graph.lanes) == ["good"] and graph.skipped == 5
    road_map = road_map_at(graph, np.zeros(2), np.pi / 2, "good", Command.FORWARD)
    assert road_map.skipped_lanes == 5 and road_map.route == ("good",)


def test_rollout_on_a_straight_lane_is_constant_velocity():
    road_map = straight_road_map()
    np.testing.assert_allclose(
        route_rollout(road_map, 8.0, FUTURE_TIMES), np.column_stack([np.zeros(6), 8.0 * FUTURE_TIMES])
    )
    # Past the route's end the rollout goes straight on.
    short = RoadMap(lanes=(Lane("a", np.array([[0.0, 0.0], [0.0, 5.0]]), 3.5),), route=("a",))
    np.testing.assert_allclose(route_rollout(short, 10.0, FUTURE_TIMES)[-1], [0.0, 30.0])
    assert route_rollout(RoadMap(lanes=()), 10.0, FUTURE_TIMES) is None


def test_rollout_follows_a_curve_from_the_ego_s_nearest_point():
    # A left-curving lane of radius 30 m starting 5 m behind the ego, which sits on it.
    curve = _arc((-30.0, 0.0), 30.0, -5.0 / 30.0, np.pi / 2, count=200)
    road_map = RoadMap(lanes=(Lane("curve", curve, 3.5),), route=("curve",))
    points = route_rollout(road_map, 10.0, FUTURE_TIMES)
    # Every waypoint lies on the circle, and 30 m of arc from the start is an angle of 1 rad.
    np.testing.assert_allclose(np.hypot(points[:, 0] + 30.0, points[:, 1]), 30.0, atol=0.05)
    np.testing.assert_allclose(points[-1], [-30.0 + 30.0 * np.cos(1.0), 30.0 * np.sin(1.0)], atol=0.05)


def test_adjacent_lanes_are_those_beside_the_ego_running_its_way():
    road_map = straight_road_map(lanes=3, width=4.0, ego_lane=1)
    np.testing.assert_allclose(adjacent_lane_offsets(road_map), [-4.0, 4.0])
    oncoming = Lane("oncoming", np.array([[-8.0, 50.0], [-8.0, -20.0]]), 4.0)
    ahead = Lane("ahead", np.array([[4.0, 10.0], [4.0, 50.0]]), 4.0)
    crowded = RoadMap(lanes=road_map.lanes + (oncoming, ahead), route=road_map.route)
    np.testing.assert_allclose(adjacent_lane_offsets(crowded), [-4.0, 4.0])


def test_lane_edges_are_half_a_width_either_side():
    left, right = straight_road_map(lanes=1, width=4.0, ego_lane=0).lanes[0].edges()
    np.testing.assert_allclose(left[:, 0], -2.0) and np.testing.assert_allclose(right[:, 0], 2.0)


@pytest.mark.parametrize(
    "road_map, field",
    [
        (RoadMap(lanes=(Lane("a", np.zeros((1, 2)), 3.5),)), "map.lanes[0].centreline"),
        (RoadMap(lanes=(Lane("a", np.zeros((2, 2)), 3.5),)), "map.lanes[0].centreline"),
        (RoadMap(lanes=(Lane("a", np.array([[0, 0], [0, 1.0]]), -1.0),)), "map.lanes[0].width"),
        (RoadMap(lanes=(Lane("a", np.array([[0, 0], [0, np.inf]]), 3.5),)), "map.lanes[0].centreline"),
        (RoadMap(lanes=straight_road_map().lanes, route=("lane-9",)), "map.route"),
        (RoadMap(lanes=straight_road_map().lanes * 2), "map.lanes"),
    ],
)
def test_a_bad_map_in_a_frame_names_the_field(road_map, field):
    with pytest.raises(FrameError, match=field.replace("[", r"\[").replace("]", r"\]")):
        make_frame(token="tok", road_map=road_map)


def _mapped_frames():
    curve = RoadMap(
        lanes=(
            Lane("c", _arc((-30.0, 0.0), 30.0, 0.0, 1.0, 9), 3.2, ("d", "e")),
            Lane("d", np.array([[0.0, 0.0], [1.0, 2.0]]), 3.0),
        ),
        route=("c", "d"),
        skipped_lanes=2,
        route_dead_end=True,
    )
    return [
        make_frame(token="a", scene_id="s0", road_map=straight_road_map()),
        make_frame(token="b", scene_id="s0"),
        make_frame(token="c", scene_id="s1", road_map=curve),
        make_frame(token="d", scene_id="s1", road_map=RoadMap(lanes=())),
    ]


def test_maps_round_trip_through_the_store(tmp_path):
    frames = _mapped_frames()
    dataset = load_dataset(write_dataset(tmp_path / "ds", frames, source="test"))
    for before, after in zip(frames, dataset.frames):
        a, b = before.observation.road_map, after.observation.road_map
        assert (a is None) == (b is None)
        if a is None:
            continue
        assert (a.route, a.skipped_lanes, a.route_dead_end) == (b.route, b.skipped_lanes, b.route_dead_end)
        assert [(lane.lane_id, lane.width, lane.successors) for lane in a.lanes] == [
            (lane.lane_id, lane.width, lane.successors) for lane in b.lanes
        ]
        for x, y in zip(a.lanes, b.lanes):
            np.testing.assert_array_equal(x.centreline, y.centreline)
    counts = dataset.manifest["counts"]
    assert (counts["frames_with_map"], counts["map_skipped_lanes"], counts["map_route_dead_ends"]) == (3, 2, 1)
    assert dataset.manifest["schema_version"] == 2


def test_a_schema_1_dataset_loads_with_no_map(tmp_path):
    path = write_dataset(tmp_path / "ds", _mapped_frames(), source="test")
    table = pq.read_table(path / "frames.parquet")
    pq.write_table(table.drop_columns(MAP_COLUMNS), path / "frames.parquet")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["schema_version"] = 1
    (path / "manifest.json").write_text(json.dumps(manifest))
    dataset = load_dataset(path)
    assert len(dataset.frames) == 4 and all(f.observation.road_map is None for f in dataset.frames)


def test_map_columns_that_disagree_name_the_frame(tmp_path):
    path = write_dataset(tmp_path / "ds", _mapped_frames(), source="test")
    table = pq.read_table(path / "frames.parquet")
    sizes = table.column("map_lane_sizes").to_pylist()
    sizes[0] = [5, 2, 2]
    index = table.schema.get_field_index("map_lane_sizes")
    field = table.schema.field(index)
    table = table.set_column(index, field, pa.array(sizes, type=field.type))
    pq.write_table(table, path / "frames.parquet")
    with pytest.raises(DatasetError, match="frame 'a', map columns disagree"):
        _ = load_dataset(path).frames  # frames are read when asked for


def test_an_unknown_schema_version_is_refused(tmp_path):
    path = write_dataset(tmp_path / "ds", _mapped_frames(), source="test")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["schema_version"] = 3
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 3, this gptdriver reads 1, 2"):
        load_dataset(path)


def test_nearest_adjacent_lanes_are_one_per_side_or_none():
    from gptdriver.frames.roadmap import nearest_adjacent_lanes

    assert nearest_adjacent_lanes(straight_road_map(lanes=4, width=4.0, ego_lane=1)) == (-4.0, 4.0)
    assert nearest_adjacent_lanes(straight_road_map(lanes=3, width=4.0, ego_lane=0)) == (None, 4.0)
    assert nearest_adjacent_lanes(straight_road_map(lanes=1, ego_lane=0)) == (None, None)


# -- following the route in closed loop ---------------------------------------------------------


def _curving_route() -> RoadMap:
    """A 3.5 m lane from the ego bending right on a 40 m radius (ego frame, y forward)."""
    angles = np.linspace(np.pi, np.pi * 0.6, 60)
    centreline = np.column_stack([40.0 + 40.0 * np.cos(angles), 40.0 * np.sin(angles)])
    return RoadMap(lanes=(Lane("bend", centreline, 3.5),), route=("bend",))


def test_a_plan_inside_the_lane_follows_the_centreline_at_its_own_progress():
    road_map = _curving_route()
    straight = np.column_stack([np.zeros(6), 3.0 * FUTURE_TIMES])  # runs straight on, bend ahead
    followed = follow_route(straight, road_map)
    assert followed is not None
    path = shapely.LineString(road_map.route_centreline())
    np.testing.assert_allclose(shapely.distance(path, shapely.points(followed)), 0.0, atol=1e-9)
    # the same arc length along the lane as each waypoint's projection: the plan's speed is kept
    np.testing.assert_allclose(
        shapely.line_locate_point(path, shapely.points(followed)),
        shapely.line_locate_point(path, shapely.points(straight)),
        atol=1e-9,
    )
    assert followed[-1, 0] > 0.5  # pulled right, round the bend


def test_a_plan_that_leaves_the_lane_is_driven_as_it_is():
    road_map = _curving_route()
    lane_change = np.column_stack([np.linspace(-0.5, -3.5, 6), 5.0 * FUTURE_TIMES])
    assert follow_route(lane_change, road_map) is None
    assert follow_route(lane_change[:1] * 0, RoadMap(lanes=())) is None
    assert follow_route(lane_change, None) is None


def test_progress_along_the_route_never_goes_backwards():
    road_map = straight_road_map()
    wobbly = np.array([[0.0, 2.0], [0.1, 5.0], [0.0, 4.0], [-0.1, 9.0], [0.0, 12.0], [0.1, 15.0]])
    followed = follow_route(wobbly, road_map)
    assert followed is not None
    assert np.all(np.diff(followed[:, 1]) >= 0)
