"""Maps from highway-env's road network: every lane type, every environment, routes by command."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from gptdriver.frames.types import Command
from gptdriver.sources.highway.config import SimulationConfig
from gptdriver.sources.highway.lanes import highway_lane_graph
from gptdriver.sources.highway.simulate import simulate_scene


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # the zero-length lane
def test_every_lane_type_is_sampled_into_a_y_up_world():
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0, 0], [100, 0], width=4.0))
    network.add_lane("b", "c", SineLane([100, 0], [200, 0], amplitude=2.0, pulsation=0.1, phase=0, width=4.0))
    network.add_lane("c", "d", CircularLane([200, 30], 30.0, np.radians(-90), np.radians(0), width=4.0))
    network.add_lane("x", "y", StraightLane([5, 5], [5, 5]))  # zero length: skipped, counted
    graph = highway_lane_graph(network)
    assert set(graph.lanes) == {"a>b>0", "b>c>0", "c>d>0"} and graph.skipped == 1
    straight, sine, circle = (graph.lanes[k] for k in ("a>b>0", "b>c>0", "c>d>0"))
    np.testing.assert_allclose(straight.centreline[[0, -1]], [[0, 0], [100, 0]])
    assert straight.width == 4.0 and straight.successors == ("b>c>0",)
    assert np.ptp(sine.centreline[:, 1]) > 3.5  # it weaves +-2 m
    # highway-env's y axis points down: its clockwise circle (y-down) turns right in the y-up world.
    np.testing.assert_allclose(np.hypot(*(circle.centreline - [200, -30]).T), 30.0, atol=1e-6)
    assert circle.centreline[-1, 1] < -29


@pytest.mark.parametrize(
    "env, duration", [("highway", 6.0), ("merge", 8.0), ("roundabout", 10.0), ("intersection", 10.0)]
)
def test_every_simulated_frame_has_a_map_with_the_ego_on_its_route(env, duration):
    result = simulate_scene(SimulationConfig(env=env, scenes=1, duration=duration).resolved(), 0)
    assert result.frames
    for frame in result.frames:
        road_map = frame.observation.road_map
        assert road_map is not None and road_map.skipped_lanes == 0 and road_map.route
        first = road_map.lane(road_map.route[0])
        # The ego is on (or changing out of) its current lane.
        assert shapely.LineString(first.centreline).distance(shapely.Point(0, 0)) < first.width
        for before, after in zip(road_map.route, road_map.route[1:]):
            assert after in road_map.lane(before).successors


def test_a_left_turn_command_routes_through_the_left_turn():
    config = SimulationConfig(
        env="intersection", scenes=1, vehicles_count=2, vehicles_density=0.1, duration=30.0
    ).resolved()
    result = simulate_scene(config, 0, destination="o1")
    turning = [f for f in result.frames if f.command is Command.LEFT and len(f.observation.road_map.route) > 1]
    assert turning
    for frame in turning:
        end = frame.observation.road_map.route_centreline()[-1]
        assert end[0] < -5.0  # the route ends well to the left of the ego
