"""A CommonRoad lanelet network as a :class:`~gptdriver.frames.lane_graph.LaneGraph`.

Each lanelet gives its centre vertices (world, y up, as the scenario's), its mean width (the mean
distance between its left and right vertices) and its successors. A lanelet whose geometry is bad
(fewer than two vertices, zero length, left and right bounds that do not pair up) is skipped and
counted.
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.lane_graph import LaneGraph


def _lanelet_entry(lanelet) -> tuple[str, np.ndarray, float, list[str]]:
    lane_id = str(lanelet.lanelet_id)
    successors = [str(s) for s in (lanelet.successor or [])]
    try:
        centre = np.asarray(lanelet.center_vertices, dtype=np.float64)
        left = np.asarray(lanelet.left_vertices, dtype=np.float64)
        right = np.asarray(lanelet.right_vertices, dtype=np.float64)
        width = (
            float(np.mean(np.linalg.norm(left - right, axis=-1))) if left.shape == right.shape and left.size else 0.0
        )
    except (TypeError, ValueError, AttributeError):
        return lane_id, np.zeros((0, 2)), 0.0, successors  # counted as skipped by LaneGraph.build
    return lane_id, centre, width, successors


def commonroad_lane_graph(lanelet_network) -> LaneGraph:
    """The lane graph of a commonroad-io ``LaneletNetwork``."""
    return LaneGraph.build(_lanelet_entry(lanelet) for lanelet in lanelet_network.lanelets)
