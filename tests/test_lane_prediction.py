"""Lane-following predictions: an object in a lane of the map drives on along it, into every
branch, at its current speed; self-reflection checks those paths beside the frame's own prediction."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.frames.lane_prediction import MAX_PATHS, lane_following_paths, objects_with_paths
from gptdriver.frames.roadmap import Lane, RoadMap
from gptdriver.frames.types import FUTURE_TIMES
from gptdriver.planners.reflection import PredictedCollisions
from gptdriver.testing import make_frame
from test_reflection import AnswerBackend, plan_one

RADIUS = 20.0
CENTRE = np.array([0.0, 30.0])  # a ring of 20 m radius around (0, 30), driven counter-clockwise


def ring_arc(start: float, end: float, points: int = 60) -> np.ndarray:
    angles = np.linspace(start, end, points)
    return CENTRE + RADIUS * np.column_stack([np.cos(angles), np.sin(angles)])


def junction_map() -> RoadMap:
    """A road from the right (x from 40 to 10, at y = 20) into a junction, then three ways: straight
    on to the left, a turn down towards -y, a turn up towards +y."""
    approach = Lane("approach", np.array([[40.0, 20.0], [10.0, 20.0]]), 4.0, ("straight", "left", "right"))
    straight = Lane("straight", np.array([[10.0, 20.0], [-40.0, 20.0]]), 4.0)
    left = Lane("left", np.array([[10.0, 20.0], [0.0, 15.0], [0.0, -20.0]]), 4.0)
    right = Lane("right", np.array([[10.0, 20.0], [0.0, 25.0], [0.0, 60.0]]), 4.0)
    return RoadMap(lanes=(approach, straight, left, right))


def moving(xy, velocity, yaw=None) -> dict:
    xy, velocity = np.asarray(xy, float), np.asarray(velocity, float)
    return {
        "xy": xy,
        "velocity": velocity,
        "yaw": float(np.arctan2(velocity[1], velocity[0])) if yaw is None else yaw,
        "predicted": xy + velocity * FUTURE_TIMES[:, None],
    }


def test_a_car_in_a_ring_keeps_to_the_ring_where_constant_velocity_leaves_it():
    ring = RoadMap(lanes=(Lane("ring", ring_arc(-np.pi / 2, 1.5 * np.pi), 4.0),))
    start = CENTRE + [RADIUS, 0.0]  # at the ring's east point, heading north at 8 m/s
    frame = make_frame(speed=5.0, objects=[moving(start, (0.0, 8.0))], road_map=ring)
    paths = lane_following_paths(frame.observation.objects, ring)
    assert paths.obj.tolist() == [0]
    # On the circle, 8 m/s of arc: the angle from the east point grows by 8 t / 20 rad.
    angles = 8.0 * FUTURE_TIMES / RADIUS
    expected = CENTRE + RADIUS * np.column_stack([np.cos(angles), np.sin(angles)])
    np.testing.assert_allclose(paths.centre[0], expected, atol=0.05)


def test_every_branch_of_a_junction_is_a_path_at_the_current_speed():
    frame = make_frame(speed=5.0, objects=[moving((20.0, 20.0), (-8.0, 0.0))], road_map=junction_map())
    paths = lane_following_paths(frame.observation.objects, frame.observation.road_map)
    assert paths.obj.tolist() == [0, 0, 0]
    ends = {tuple(np.round(centre[-1], 1)) for centre in paths.centre}
    # 24 m in 3 s: 10 m to the junction, then 14 m along each branch (the turns' first bend is 11.18 m).
    assert (-4.0, 20.0) in ends
    assert any(x == 0.0 and y < 15.0 for x, y in ends) and any(x == 0.0 and y > 25.0 for x, y in ends)
    travelled = np.hypot(*np.diff(np.vstack([[20.0, 20.0], paths.centre[0]]), axis=0).T).sum()
    assert travelled == pytest.approx(24.0, abs=0.5)


def test_objects_off_the_map_standing_or_heading_the_wrong_way_get_no_path():
    road = junction_map()
    objects = [
        moving((20.0, 40.0), (-8.0, 0.0)),  # 20 m off every lane
        moving((20.0, 20.0), (-0.5, 0.0)),  # in the lane, but barely moving
        moving((20.0, 20.0), (8.0, 0.0)),  # in the lane, driving against it
        moving((-60.0, 20.0), (-8.0, 0.0)),  # past the end of the last lane
    ]
    frame = make_frame(speed=5.0, objects=objects, road_map=road)
    assert len(lane_following_paths(frame.observation.objects, road)) == 0
    assert len(lane_following_paths(frame.observation.objects, None)) == 0
    assert len(lane_following_paths(make_frame(speed=5.0, road_map=road).observation.objects, road)) == 0


def test_a_long_chain_of_branches_is_capped_per_object():
    fan = [Lane("in", np.array([[40.0, 20.0], [10.0, 20.0]]), 4.0, tuple(f"out{i}" for i in range(10)))]
    fan += [Lane(f"out{i}", np.array([[10.0, 20.0], [-30.0, 20.0 + 4.0 * i]]), 4.0) for i in range(10)]
    road = RoadMap(lanes=tuple(fan))
    frame = make_frame(speed=5.0, objects=[moving((20.0, 20.0), (-8.0, 0.0))], road_map=road)
    assert len(lane_following_paths(frame.observation.objects, road)) == MAX_PATHS


def test_the_paths_join_the_objects_as_extra_rows_of_their_object():
    frame = make_frame(
        speed=5.0, objects=[moving((20.0, 20.0), (-8.0, 0.0)), moving((-5.0, 5.0), (0.0, 0.0))], road_map=junction_map()
    )
    objects = frame.observation.objects
    paths = lane_following_paths(objects, frame.observation.road_map)
    joined = objects_with_paths(objects, paths)
    assert len(joined) == 2 + 3 and joined.categories[2:] == (objects.categories[0],) * 3
    np.testing.assert_array_equal(joined.boxes[2:], np.repeat(objects.boxes[:1], 3, axis=0))
    np.testing.assert_array_equal(joined.predicted_future[2:], paths.centre)
    assert objects_with_paths(objects, lane_following_paths(objects, None)) is objects


def test_reflection_sees_a_ring_car_turning_into_the_ego_that_constant_velocity_misses():
    """The ego crawls north at 3 m/s into a ring whose south point is 10 m ahead; a car in the ring,
    25 m of arc before that point, comes round at 10 m/s. Constant velocity sends it straight on to
    the south-east, still 9.5 m left of the ego at 3 s; along the ring it reaches the south point at
    2.5 s, when the ego's front is there."""
    ring = RoadMap(lanes=(Lane("ring", ring_arc(np.pi, 2.5 * np.pi), 4.0),))  # west, south, east, north
    angle = 1.5 * np.pi - 25.0 / RADIUS
    start = CENTRE + RADIUS * np.array([np.cos(angle), np.sin(angle)])
    car = moving(start, 10.0 * np.array([-np.sin(angle), np.cos(angle)]))  # counter-clockwise
    crawl = np.column_stack([np.zeros(6), 3.0 * FUTURE_TIMES])
    without_map = make_frame(speed=3.0, objects=[car])
    with_map = make_frame(speed=3.0, objects=[car], road_map=ring)
    assert PredictedCollisions(without_map.observation, lanes=True).first_hit(crawl) is None
    # With the map but without the lanes (the default), the frame's own prediction misses it too.
    assert PredictedCollisions(with_map.observation).first_hit(crawl) is None
    hit = PredictedCollisions(with_map.observation, lanes=True).first_hit(crawl)
    assert hit is not None and hit.object_index == 0 and not hit.while_stopping
    assert 2.0 <= hit.time_s <= 2.5
    assert np.hypot(*(hit.position - (CENTRE + [0.0, -RADIUS]))) < 6.0  # near the ring's south point
    # The planner checks the lanes only when asked (plan --reflection-lanes).
    assert plan_one(with_map, AnswerBackend(crawl)).reflection is None
    lanes = plan_one(with_map, AnswerBackend(crawl), reflection_lanes=True)
    assert lanes.reflection is not None and lanes.reflection.object_index == 0
    assert PredictedCollisions(with_map.observation, lanes=True).first_hit(lanes.trajectory) is None
