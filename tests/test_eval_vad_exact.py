"""The grid collision is cell-exact to VAD's reference: checked against cv2.fillPoly and
skimage.draw.polygon, used as VAD uses them (tests/eval_vad_reference.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eval_vad_reference import (
    _corners_in_image,
    _ego_footprint,
    box_collisions,
    occupancy,
    random_frames,
    random_plans,
    stp3_metrics,
)
from gptdriver.evaluation.collision import trajectory_collisions
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.evaluation.metrics import Convention
from gptdriver.evaluation.occupancy import EGO_COL_OFFSETS, EGO_ROW_OFFSETS, box_vertices_px, polygon_fill_contains
from gptdriver.frames.collision import object_steps
from gptdriver.frames.plan import Plan

CELLS = 200
ALL_ROWS, ALL_COLS = (a.reshape(1, -1) for a in np.meshgrid(np.arange(CELLS), np.arange(CELLS), indexing="ij"))


def random_polygons(rng, count):
    """Quadrilaterals of every kind: rotated boxes, tiny or degenerate ones, ones far outside the image."""
    polygons = []
    for i in range(count):
        kind = i % 4
        if kind == 0:
            centre, yaw = rng.uniform(-15, 215, 2), rng.uniform(-np.pi, np.pi)
            half = rng.uniform(0.3, 12, 2)
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * half
            rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            polygons.append(np.round(corners @ rotation.T + centre))
        elif kind == 1:
            polygons.append(rng.integers(-2, 202, 2) + rng.integers(-2, 3, (4, 2)))
        elif kind == 2:
            polygons.append(rng.integers(-400, 600, (4, 2)))
        else:
            polygons.append(rng.choice([-1, 0, 1, 99, 100, 198, 199, 200], (4, 2)))
    return np.array(polygons, dtype=np.int64)


def test_fill_matches_cv2_fillpoly_on_every_cell():
    polygons = random_polygons(np.random.default_rng(0), 192)
    for batch in np.array_split(polygons, 6):
        n = len(batch)
        mine = polygon_fill_contains(batch, np.repeat(ALL_ROWS, n, 0), np.repeat(ALL_COLS, n, 0))
        for polygon, filled in zip(batch, mine):
            image = np.zeros((CELLS, CELLS))
            cv2.fillPoly(image, [polygon.astype(np.int32)], 1.0)
            np.testing.assert_array_equal(
                filled.reshape(CELLS, CELLS), image > 0, err_msg=f"polygon {polygon.tolist()}"
            )
            # grid_collisions' pre-filter relies on the fill staying inside the clipped vertex box.
            rows, cols = np.nonzero(image)
            if rows.size:
                low, high = np.clip(polygon.min(0), 0, CELLS - 1), np.clip(polygon.max(0), 0, CELLS - 1)
                assert low[0] <= cols.min() and cols.max() <= high[0] and low[1] <= rows.min() and rows.max() <= high[1]


def test_ego_footprint_matches_skimage_polygon():
    reference = {tuple(cell) for cell in _ego_footprint()}
    assert set(zip(EGO_ROW_OFFSETS.tolist(), EGO_COL_OFFSETS.tolist())) == reference
    assert len(reference) == 32  # 8 rows along the length, 4 columns across


def test_box_vertices_match_vad_corners_including_half_cell_ties():
    rng = np.random.default_rng(1)
    n = 3000
    # Quarter-metre positions, axis-aligned yaws and sizes like 4.5 m put corners on half cells.
    centre = np.round(rng.uniform(-60, 60, (n, 2)) * 4) / 4
    yaw = np.where(rng.random(n) < 0.5, rng.choice([0.0, np.pi / 2, -np.pi / 2, np.pi], n), rng.uniform(-4, 4, n))
    length, width = rng.choice([4.5, 2.25, 0.5, 4.084], n), rng.choice([1.9, 0.75, 2.0], n)
    mine = box_vertices_px(centre, yaw, length, width)
    for i in range(n):
        np.testing.assert_array_equal(mine[i], _corners_in_image(*centre[i], yaw[i], length[i], width[i]))


@pytest.fixture(scope="module")
def scene():
    frames = random_frames(48, objects_per_frame=30, seed=3)
    return frames, random_plans(frames, seed=3)


@pytest.mark.parametrize("convention", [Convention.UNIAD, Convention.STP3])
def test_per_step_collisions_match_vad_on_random_frames(scene, convention):
    frames, plans = scene
    classes = convention.occupancy_classes
    objects = object_steps(frames, classes)
    truth = np.array([f.truth.future for f in frames])
    plan_hits = trajectory_collisions(plans, objects, "grid")
    human_hits = trajectory_collisions(truth, objects, "grid")
    reference_plan = np.zeros_like(plan_hits)
    reference_human = np.zeros_like(human_hits)
    for i, frame in enumerate(frames):
        grid = occupancy(frame, classes)
        reference_plan[i], reference_human[i] = box_collisions(plans[i], grid), box_collisions(frame.truth.future, grid)
    assert reference_plan.sum() >= 30  # the comparison means something
    np.testing.assert_array_equal(plan_hits, reference_plan)
    np.testing.assert_array_equal(human_hits, reference_human)


def test_stp3_numbers_match_vad(scene):
    frames, plans = scene
    result = evaluate_plans(frames, {f.token: Plan(f.token, p) for f, p in zip(frames, plans)}, "stp3", "grid")
    reference = stp3_metrics(frames, plans, Convention.STP3.occupancy_classes)
    for key in ("1s", "2s", "3s"):
        assert result.l2[key] == pytest.approx(reference["l2"][key], rel=1e-12)
        assert result.collision[key] == pytest.approx(reference["collision"][key], rel=1e-12, abs=1e-12)
    assert result.collision["3s"] > 0
