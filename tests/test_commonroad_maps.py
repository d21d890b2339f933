"""Maps from a CommonRoad lanelet network: lanelets, the ego's lanelet, successors, bad geometry."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.frames.lane_graph import current_lane
from gptdriver.frames.roadmap import adjacent_lane_offsets
from gptdriver.sources.commonroad import CommonRoadImportConfig, load_commonroad_frames, read_scenario
from test_import_commonroad import write_scenario


def _lanelet(lanelet_id: int, x: float, y0: float, y1: float, successor=(), width: float = 3.5):
    from commonroad.scenario.lanelet import Lanelet

    y = np.linspace(y0, y1, 11)
    centre = np.column_stack([np.full_like(y, x), y])
    return Lanelet(
        centre - [width / 2, 0.0], centre, centre + [width / 2, 0.0], lanelet_id, successor=list(successor) or None
    )


@pytest.fixture(scope="module")
def mapped_file(tmp_path_factory):
    lanelets = [
        _lanelet(101, 0.0, -50.0, 40.0, successor=[102]),  # vehicle A's lane, driving north along x = 0
        _lanelet(102, 0.0, 40.0, 200.0),
        _lanelet(103, 3.5, -50.0, 200.0),  # the lane to its right, where B starts (ids: not the vehicles')
    ]
    return write_scenario(tmp_path_factory.mktemp("mapped") / "ZAM_Test-7_1_T-1.xml", lanelets=lanelets)


def test_the_lanelet_network_becomes_a_lane_graph(mapped_file):
    graph = read_scenario(mapped_file).lane_graph
    assert set(graph.lanes) == {"101", "102", "103"} and graph.skipped == 0
    assert graph.lanes["101"].successors == ("102",) and graph.lanes["101"].width == pytest.approx(3.5)
    assert current_lane(graph, np.array([0.2, 10.0]), np.pi / 2) == "101"
    assert current_lane(graph, np.array([3.4, 10.0]), np.pi / 2) == "103"
    assert current_lane(graph, np.array([0.0, 40.0]), np.pi / 2) == "102"  # at the joint: the lane it enters
    assert current_lane(graph, np.array([0.0, 10.0]), -np.pi / 2) is None  # driving against the lane
    assert current_lane(graph, np.array([20.0, 10.0]), np.pi / 2) is None  # off the road


def test_imported_frames_carry_the_map_with_the_route_through_successors(mapped_file):
    frames = {f.token: f for f in load_commonroad_frames([mapped_file], CommonRoadImportConfig(workers=1)).frames}
    road_map = frames["ZAM_Test-7_1_T-1/1/20"].observation.road_map  # A at (0, 20) heading north
    assert road_map.route == ("101", "102")
    np.testing.assert_allclose(road_map.lane("101").centreline[[0, -1]], [[0.0, -70.0], [0.0, 20.0]], atol=1e-6)
    # Cropped at the first vertex past 100 m (the lanelet has one every 16 m: 20, 36, .., 100, 116).
    np.testing.assert_allclose(road_map.route_centreline()[-1], [0.0, 116.0], atol=1e-6)
    np.testing.assert_allclose(adjacent_lane_offsets(road_map), [3.5], atol=1e-6)  # the lane to the right


def test_a_file_without_lanelets_gives_frames_without_a_map(tmp_path):
    path = write_scenario(tmp_path / "ZAM_Test-7_1_T-1.xml")
    assert read_scenario(path).lane_graph is None
    frames = load_commonroad_frames([path], CommonRoadImportConfig(workers=1)).frames
    assert frames and all(f.observation.road_map is None for f in frames)
