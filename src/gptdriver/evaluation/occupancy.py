"""Collision on the BEV occupancy grid, cell for cell as VAD's ``PlanningMetric`` (ST-P3 convention).

The grid covers x, y in [-50, 50) m at 0.5 m: 200 x 200 cells, image-style: column from x, row from
-y (row 0 is y = +50 m). VAD decides single cells with these rules, reproduced here exactly:

* **Objects.** Each box's 4 corners (length along its heading) become image coordinates
  ``col = (x + 50) / 0.5``, ``row = (50 - y) / 0.5``, are rounded to integers (numpy's
  round-half-to-even) and filled with OpenCV's ``cv2.fillPoly``. That fill is the union of the
  polygon's 8-connected Bresenham outline (``cv2.line``) and, on each row, the spans between pairs
  of edges (fixed point, 16 fractional bits, ``ceil(left) .. floor(right)``), with OpenCV's
  clipping of lines and edges at the image border. :func:`polygon_fill_contains` evaluates that rule
  for any set of cells at once instead of painting whole images.
* **Ego.** The ego rectangle (4.084 m x 1.85 m, its centre 0.5 m ahead of the waypoint, axis-aligned)
  is rasterised once around the origin as scikit-image's ``polygon`` does (cell centres inside,
  edges half-open): 8 rows x 4 columns. For a waypoint (x, y), row offsets are shifted by
  ``200 - y / 0.5`` and column offsets by ``x / 0.5``, truncated to integers and clipped to the
  grid, so an ego box leaving the grid is pressed against its border as in VAD.
* Trajectories are cast to float32 first, as the reference evaluations hold them in float32 tensors.

Collision at a step: any ego cell is occupied by any object box of that step. The tests check all
of this against a plain VAD-style implementation that calls ``cv2.fillPoly`` and
``skimage.draw.polygon``. One known limit: VAD computes object corners in float32, here they are
float64, so a corner within ~1e-6 of a half cell may round the other way (never systematically).
"""

from __future__ import annotations

import numpy as np

from gptdriver.frames.collision import EGO_FORWARD_OFFSET_M, EGO_LENGTH_M, EGO_WIDTH_M

GRID_CELLS = 200
GRID_RESOLUTION_M = 0.5
GRID_HALF_EXTENT_M = 50.0

_XY_SHIFT = 16  # OpenCV's fixed-point fraction bits in polygon filling
_FRACTION = (1 << _XY_SHIFT) - 1


# ---------------------------------------------------------------------------------------------
# Object boxes -> polygon vertices in image coordinates
# ---------------------------------------------------------------------------------------------


def box_vertices_px(centre: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Rounded image vertices (M, 4, 2) as (col, row) int64 of boxes given by centre (M, 2) ego-frame
    metres, yaw (M,) CCW from +x, length along the heading and width (M,) metres.

    Corner order and arithmetic follow VAD's ``_get_poly_region_in_image`` (the order matters where
    OpenCV clips an edge at the border, the arithmetic where a corner lands on a half cell).
    """
    centre = np.asarray(centre, dtype=np.float64)
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    half_l, half_w = (
        (np.asarray(length, dtype=np.float64) / 2)[:, None],
        (np.asarray(width, dtype=np.float64) / 2)[:, None],
    )
    # Box-frame corners: (+l, +w), (-l, +w), (-l, -w), (+l, -w) halves.
    along = np.concatenate([half_l, -half_l, -half_l, half_l], axis=1)
    across = np.concatenate([half_w, half_w, -half_w, -half_w], axis=1)
    x = (cos * along + -sin * across) + centre[:, :1]
    y = (sin * along + cos * across) + centre[:, 1:]
    start = -GRID_HALF_EXTENT_M + GRID_RESOLUTION_M / 2  # VAD's bev_start_position (a cell centre)
    col = ((x - start) + GRID_RESOLUTION_M / 2) / GRID_RESOLUTION_M
    row = ((-y - start) + GRID_RESOLUTION_M / 2) / GRID_RESOLUTION_M
    return np.stack([np.round(col), np.round(row)], axis=-1).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# cv2.fillPoly, evaluated at chosen cells
# ---------------------------------------------------------------------------------------------


def _c_div(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """C integer division (truncates toward zero); denominators of 0 give 0 (callers mask them)."""
    safe = np.where(denominator == 0, 1, denominator)
    quotient = np.abs(numerator) // np.abs(safe)
    return np.where((numerator < 0) != (safe < 0), -quotient, quotient)


def _clip_codes(x, y, last):
    return (x < 0) * 1 + (x > last) * 2 + (y < 0) * 4 + (y > last) * 8


def _clip_line(x1, y1, x2, y2, size: int):
    """OpenCV's ``clipLine`` for an image of size x size, on arrays of int64 endpoints.

    Returns the (possibly partly) clipped endpoints and whether the line touches the image.
    Endpoint 1 is clipped first and the clipped value feeds endpoint 2's, as in OpenCV.
    """
    last = size - 1
    c1, c2 = _clip_codes(x1, y1, last), _clip_codes(x2, y2, last)
    todo = ((c1 & c2) == 0) & ((c1 | c2) != 0)

    clip = todo & ((c1 & 12) != 0)
    a = np.where(c1 < 8, 0, last)
    x1 = np.where(clip, x1 + _c_div((a - y1) * (x2 - x1), y2 - y1), x1)
    y1 = np.where(clip, a, y1)
    c1 = np.where(clip, (x1 < 0) * 1 + (x1 > last) * 2, c1)

    clip = todo & ((c2 & 12) != 0)
    a = np.where(c2 < 8, 0, last)
    x2 = np.where(clip, x2 + _c_div((a - y2) * (x2 - x1), y2 - y1), x2)
    y2 = np.where(clip, a, y2)
    c2 = np.where(clip, (x2 < 0) * 1 + (x2 > last) * 2, c2)

    todo = todo & ((c1 & c2) == 0) & ((c1 | c2) != 0)
    clip = todo & (c1 != 0)
    a = np.where(c1 == 1, 0, last)
    y1 = np.where(clip, y1 + _c_div((a - x1) * (y2 - y1), x2 - x1), y1)
    x1 = np.where(clip, a, x1)
    c1 = np.where(clip, 0, c1)

    clip = todo & (c2 != 0)
    a = np.where(c2 == 1, 0, last)
    y2 = np.where(clip, y2 + _c_div((a - x2) * (y2 - y1), x2 - x1), y2)
    x2 = np.where(clip, a, x2)
    c2 = np.where(clip, 0, c2)
    return x1, y1, x2, y2, (c1 | c2) == 0


def _on_line(x1, y1, x2, y2, inside, qx, qy):
    """Is cell (qx, qy) one of the pixels ``cv2.line`` (8-connected) draws from (x1, y1) to (x2, y2)?

    Endpoints (P,) are already clipped; ``inside`` (P,) is False for lines missing the image;
    queries (P, K). OpenCV walks from the left end; along the major axis step k the minor offset is
    ceil(minor * k / major - 1/2), so ties round back toward the start.
    """
    flip = x2 < x1
    sx, sy = np.where(flip, x2, x1), np.where(flip, y2, y1)
    ex, ey = np.where(flip, x1, x2), np.where(flip, y1, y2)
    dx, dy = ex - sx, ey - sy
    ady, y_dir = np.abs(dy), np.where(dy < 0, -1, 1)
    steep = ady > dx
    sx, sy, dx, ady, y_dir, steep, inside = (v[:, None] for v in (sx, sy, dx, ady, y_dir, steep, inside))

    # Shallow: one pixel per column.
    k = qx - sx
    minor = -((dx - 2 * ady * k) // np.maximum(2 * dx, 1))
    shallow_hit = (k >= 0) & (k <= dx) & (qy == sy + y_dir * minor)
    # Steep: one pixel per row.
    k = (qy - sy) * y_dir
    minor = -((ady - 2 * dx * k) // np.maximum(2 * ady, 1))
    steep_hit = (k >= 0) & (k <= ady) & (qx == sx + minor)
    return inside & np.where(steep, steep_hit, shallow_hit)


def polygon_fill_contains(
    vertices: np.ndarray, rows: np.ndarray, cols: np.ndarray, size: int = GRID_CELLS
) -> np.ndarray:
    """Would ``cv2.fillPoly(image, [vertices], 1)`` on a size x size image set these cells?

    vertices: (P, V, 2) int (col, row) polygons; rows, cols: (P, K) cells to test, each inside the
    image. Returns (P, K) bool. Emulates OpenCV's ``CollectPolyEdges`` + ``FillEdgeCollection``
    (LINE_8, shift 0) as of OpenCV 4.8+, where edges crossing the border are rebuilt from their
    clipped ends; older versions differ only for edges that leave the image.
    """
    vertices = np.asarray(vertices, dtype=np.int64)
    rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
    n_vertices = vertices.shape[1]
    filled = np.zeros(rows.shape, dtype=bool)
    span_x = []  # per edge: fixed-point x at each query row, or the sentinel where not active
    inactive = np.iinfo(np.int64).max
    for i in range(n_vertices):
        x0, y0 = vertices[:, i - 1, 0], vertices[:, i - 1, 1]  # OpenCV's edge i runs v[i-1] -> v[i]
        x1, y1 = vertices[:, i, 0], vertices[:, i, 1]
        cx0, cy0, cx1, cy1, inside = _clip_line(x0, y0, x1, y1, size)
        filled |= _on_line(cx0, cy0, cx1, cy1, inside, cols, rows)

        # The fill edge: from the clipped ends where the line needed clipping, else the vertices.
        use_clipped_y = cy0 != cy1
        ey0, ey1 = np.where(use_clipped_y, cy0, y0), np.where(use_clipped_y, cy1, y1)
        fx0, fx1 = cx0 << _XY_SHIFT, cx1 << _XY_SHIFT
        slope = _c_div(fx1 - fx0, ey1 - ey0)
        downward = y0 < y1
        top, bottom = np.where(downward, y0, y1), np.where(downward, y1, y0)
        x_at_top = np.where(downward, fx0 + (y0 - ey0) * slope, fx1 + (y1 - ey1) * slope)
        active = (y0 != y1)[:, None] & (top[:, None] <= rows) & (rows < bottom[:, None])
        x_at_row = x_at_top[:, None] + (rows - top[:, None]) * slope[:, None]
        span_x.append(np.where(active, x_at_row, inactive))

    # Active edges pair up left to right (even-odd); each pair fills ceil(left) .. floor(right).
    edges_x = np.sort(np.stack(span_x, axis=-1), axis=-1)
    for left in range(0, n_vertices - 1, 2):
        a, b = edges_x[..., left], edges_x[..., left + 1]
        pair = b != inactive
        filled |= pair & (((a + _FRACTION) >> _XY_SHIFT) <= cols) & (cols <= (b >> _XY_SHIFT))
    return filled


# ---------------------------------------------------------------------------------------------
# Ego cells
# ---------------------------------------------------------------------------------------------


def _ego_cell_offsets() -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets (32,) of VAD's ego footprint before a waypoint's shift.

    VAD writes the ego rectangle in (forward, lateral) metres, maps it to cells with
    ``(p - (-49.75)) / 0.5`` and rasterises it with skimage's ``polygon`` (rows from the forward
    coordinate): the integer points p with lo <= p < hi on both axes for this axis-aligned box.
    """
    start = -GRID_HALF_EXTENT_M + GRID_RESOLUTION_M / 2
    forward = (np.array([-EGO_LENGTH_M / 2, EGO_LENGTH_M / 2]) + EGO_FORWARD_OFFSET_M - start) / GRID_RESOLUTION_M
    lateral = (np.array([-EGO_WIDTH_M / 2, EGO_WIDTH_M / 2]) - start) / GRID_RESOLUTION_M
    row_offsets = np.arange(np.ceil(forward[0]), np.ceil(forward[1]), dtype=np.int64)
    col_offsets = np.arange(np.ceil(lateral[0]), np.ceil(lateral[1]), dtype=np.int64)
    rows, cols = np.meshgrid(row_offsets, col_offsets, indexing="ij")
    return rows.ravel(), cols.ravel()


EGO_ROW_OFFSETS, EGO_COL_OFFSETS = _ego_cell_offsets()


def ego_cells(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells of the ego box at waypoints positions (..., 2) ego frame metres.

    Returns rows and cols (..., 32) int64, clipped to the grid as VAD does.
    """
    positions = np.asarray(positions, dtype=np.float32)
    # x / 0.5 is exact in float32; the sums with integer offsets are exact in float64.
    shifted_x = (positions[..., 0] / np.float32(GRID_RESOLUTION_M)).astype(np.float64)
    shifted_y = (positions[..., 1] / np.float32(GRID_RESOLUTION_M)).astype(np.float64)
    rows = (GRID_CELLS - (shifted_y[..., None] + EGO_ROW_OFFSETS)).astype(np.int32)
    cols = (shifted_x[..., None] + EGO_COL_OFFSETS).astype(np.int32)
    return np.clip(rows, 0, GRID_CELLS - 1).astype(np.int64), np.clip(cols, 0, GRID_CELLS - 1).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# Collisions
# ---------------------------------------------------------------------------------------------


def grid_collisions(
    positions: np.ndarray,
    object_index: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
) -> np.ndarray:
    """Per waypoint: does the ego box hit a cell occupied by one of its object boxes?

    positions: (W, 2) ego waypoints, metres (one per frame and step, flattened).
    object_index: (M,) which waypoint each object box belongs to (its frame and step).
    centre (M, 2), yaw (M,), length (M,), width (M,): the object boxes, as in :func:`box_vertices_px`.
    Returns (W,) bool.
    """
    rows, cols = ego_cells(positions)  # (W, 32)
    hit = np.zeros(len(positions), dtype=bool)
    if len(object_index) == 0:
        return hit
    # Pre-filters. The fill never leaves its vertices' bounding box clipped to the image (the tests
    # check this against OpenCV), and the vertices lie within half a diagonal (+ rounding) of the
    # centre: a circle test first, exact vertices only for what is left.
    ego_low = np.stack([cols.min(axis=1), rows.min(axis=1)], axis=-1)[object_index]
    ego_high = np.stack([cols.max(axis=1), rows.max(axis=1)], axis=-1)[object_index]
    centre_px = (
        np.column_stack([centre[:, 0] + GRID_HALF_EXTENT_M, GRID_HALF_EXTENT_M - centre[:, 1]]) / GRID_RESOLUTION_M
    )
    reach = (np.hypot(length, width) / 2 / GRID_RESOLUTION_M + 1.0)[:, None]
    low = np.clip(np.floor(centre_px - reach), 0, GRID_CELLS - 1)
    high = np.clip(np.ceil(centre_px + reach), 0, GRID_CELLS - 1)
    near = np.flatnonzero(np.all((low <= ego_high) & (ego_low <= high), axis=1))
    if near.size == 0:
        return hit
    vertices = box_vertices_px(centre[near], yaw[near], length[near], width[near])
    low = np.clip(vertices.min(axis=1), 0, GRID_CELLS - 1)
    high = np.clip(vertices.max(axis=1), 0, GRID_CELLS - 1)
    overlapping = np.all((low <= ego_high[near]) & (ego_low[near] <= high), axis=1)
    candidates, vertices = near[overlapping], vertices[overlapping]
    if candidates.size == 0:
        return hit
    waypoint = object_index[candidates]
    touched = polygon_fill_contains(vertices, rows[waypoint], cols[waypoint]).any(axis=1)
    hit[waypoint[touched]] = True
    return hit
