"""highway-env's road network as a :class:`~gptdriver.frames.lane_graph.LaneGraph`.

Every lane object (straight, sine and circular alike) is sampled through its own
``position(longitudinal, 0)`` at most ``SAMPLE_SPACING_M`` apart, flipped into the y-up world the
recorder uses; its width is the mean of ``width_at`` over those samples. Lane ids are highway-env's
lane indexes written ``from>to>index``, as the recorder writes each vehicle's lane. Successors are
found by geometry (a lane starting where another ends). A lane that highway-env cannot sample
(zero or non-finite length, an exception from its geometry) is skipped and counted.
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.geometry import y_down_to_y_up
from gptdriver.frames.lane_graph import LaneGraph

SAMPLE_SPACING_M = 2.0
# highway-env's straight highway is 10 km long; beyond this a lane is sampled coarser (it is
# straight there) so that a graph stays small. Cropping keeps at most one sample beyond the map.
MAX_SAMPLES = 2000


def lane_id(index: tuple) -> str:
    return ">".join(str(part) for part in index)


def _sampled(lane) -> tuple[np.ndarray, float] | None:
    """(P, 2) y-up world centreline and mean width of one highway-env lane, or None."""
    try:
        length = float(lane.length)
        if not np.isfinite(length) or length <= 0:
            return None
        count = int(min(MAX_SAMPLES, max(2, np.ceil(length / SAMPLE_SPACING_M) + 1)))
        along = np.linspace(0.0, length, count)
        points = np.array([lane.position(s, 0.0) for s in along], dtype=np.float64)
        width = float(np.mean([lane.width_at(s) for s in along]))
    except (ArithmeticError, ValueError, TypeError, AttributeError):
        return None
    return y_down_to_y_up(points), width


def highway_lane_graph(network) -> LaneGraph:
    """The lane graph of a highway-env ``RoadNetwork``."""

    def lanes():
        for start, ends in network.graph.items():
            for end, lane_objects in ends.items():
                for index, lane in enumerate(lane_objects):
                    sampled = _sampled(lane)
                    # An unsampleable lane goes in as no points, so that the graph counts it.
                    points, width = sampled if sampled is not None else (np.zeros((0, 2)), 0.0)
                    yield lane_id((start, end, index)), points, width, None

    return LaneGraph.build(lanes())
