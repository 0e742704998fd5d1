"""Hand-computed checks of stamp_deploy.geometry.boxes."""

from __future__ import annotations

import ast
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from stamp_deploy.geometry import boxes as B
from stamp_deploy.geometry.boxes import (
    bev_corners,
    bev_iou_matrix,
    bev_polygons,
    points_in_boxes,
    rotated_nms,
)


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0):
    return [x, y, z, l, w, h, yaw]


def arr(*bs):
    return np.array(bs, dtype=np.float64)


# ----------------------------------------------------------------- corners / polygons


def test_corners_axis_aligned_ccw():
    c = bev_corners(arr(box(x=1, y=2, l=4, w=2)))
    assert c.shape == (1, 4, 2)
    np.testing.assert_allclose(c[0], [[3, 3], [-1, 3], [-1, 1], [3, 1]])


def test_corners_yaw_90_and_ccw_for_any_yaw():
    c = bev_corners(arr(box(l=4, w=2, yaw=math.pi / 2)))[0]
    # front-left of a box heading +y is at (-w/2, +l/2)
    np.testing.assert_allclose(c, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    yaws = np.linspace(-3 * math.pi, 3 * math.pi, 37)
    cs = bev_corners(np.array([box(yaw=t) for t in yaws]))
    x, y = cs[..., 0], cs[..., 1]
    signed = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    np.testing.assert_allclose(signed, 8.0)


def test_polygons():
    polys = bev_polygons(arr(box(l=4, w=2), box(x=10, l=3, w=1, yaw=0.3)))
    assert len(polys) == 2
    assert all(isinstance(p, shapely.Polygon) for p in polys)
    assert polys[0].area == pytest.approx(8.0)
    assert polys[1].area == pytest.approx(3.0)
    assert polys[0].exterior.is_ccw
    assert bev_polygons(np.zeros((0, 7))) == []


# ------------------------------------------------------------------------------- IoU


def test_iou_identical_is_one():
    b = arr(box(x=123.4, y=-56.7, yaw=0.77))
    assert bev_iou_matrix(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_iou_axis_aligned_known_overlap():
    # A: [-2, 2] x [-1, 1] (area 8); B: [-1, 3] x [-0.5, 1.5] (area 8)
    # intersection [-1, 2] x [-0.5, 1] = 3 * 1.5 = 4.5; union 16 - 4.5 = 11.5
    a = arr(box())
    b = arr(box(x=1.0, y=0.5))
    assert bev_iou_matrix(a, b)[0, 0] == pytest.approx(4.5 / 11.5)


def test_iou_rotated_90_degrees():
    # [-2, 2] x [-1, 1] vs [-1, 1] x [-2, 2]: intersection 2 x 2 = 4, union 12
    a = arr(box(l=4, w=2))
    b = arr(box(l=4, w=2, yaw=math.pi / 2))
    assert bev_iou_matrix(a, b)[0, 0] == pytest.approx(1.0 / 3.0)
    # 180 degrees is the same footprint
    c = arr(box(l=4, w=2, yaw=math.pi))
    assert bev_iou_matrix(a, c)[0, 0] == pytest.approx(1.0)


def test_iou_ignores_height_and_z():
    a = arr(box(z=0.0, h=1.0))
    b = arr(box(z=10.0, h=3.0))
    assert bev_iou_matrix(a, b)[0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("d", [0.0, 0.5, 1.0, 2.0, 3.5])
def test_iou_shift_formula(d):
    l = 4.0
    a = arr(box(l=l))
    b = arr(box(x=d, l=l))
    assert bev_iou_matrix(a, b)[0, 0] == pytest.approx((l - d) / (l + d))


def test_iou_disjoint_and_touching_are_zero():
    a = arr(box())
    b = arr(box(x=4.0), box(x=10.0, y=10.0))
    np.testing.assert_allclose(bev_iou_matrix(a, b), [[0.0, 0.0]], atol=1e-12)


def test_iou_empty_shapes():
    a = arr(box(), box(x=1))
    assert bev_iou_matrix(a, np.zeros((0, 7))).shape == (2, 0)
    assert bev_iou_matrix(np.zeros((0, 7)), a).shape == (0, 2)
    assert bev_iou_matrix([], []).shape == (0, 0)


def _dense_iou(a, b):
    pa = np.array(bev_polygons(a))[:, None]
    pb = np.array(bev_polygons(b))[None, :]
    inter = shapely.area(shapely.intersection(pa, pb))
    return inter / (shapely.area(pa) + shapely.area(pb) - inter)


def _random_boxes(rng, n, spread=30.0):
    return np.column_stack(
        [
            rng.uniform(-spread, spread, n),
            rng.uniform(-spread, spread, n),
            rng.uniform(-1, 1, n),
            rng.uniform(1.0, 6.0, n),
            rng.uniform(0.5, 3.0, n),
            rng.uniform(1.0, 2.0, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )


def test_iou_matches_dense_bruteforce():
    rng = np.random.default_rng(0)
    a = _random_boxes(rng, 40, spread=8.0)
    b = _random_boxes(rng, 35, spread=8.0)
    m = bev_iou_matrix(a, b)
    assert (m > 0).sum() > 20  # the case actually has overlaps
    np.testing.assert_allclose(m, _dense_iou(a, b), atol=1e-9)


def test_iou_200x200_is_fast():
    rng = np.random.default_rng(1)
    a = _random_boxes(rng, 200)
    b = a + rng.normal(scale=0.2, size=a.shape) * [1, 1, 0, 0, 0, 0, 1]
    t0 = time.perf_counter()
    m = bev_iou_matrix(a, b)
    elapsed = time.perf_counter() - t0
    assert m.shape == (200, 200)
    assert np.all(np.diag(m) > 0.0)
    assert elapsed < 1.0
    np.testing.assert_allclose(m, _dense_iou(a, b), atol=1e-9)


box_strategy = st.tuples(
    st.floats(-100, 100),
    st.floats(-100, 100),
    st.floats(-5, 5),
    st.floats(0.1, 12),
    st.floats(0.1, 12),
    st.floats(0.1, 5),
    st.floats(-10, 10),
)


def test_iou_of_nested_boxes_with_collinear_edges():
    """One box inside another of the same width and heading: a case GEOS's floating overlay gets wrong."""
    a = np.array([[0, 0, 0, 3.0, 1.1875, 1.0, 4.359375]])
    b = np.array([[0, 0, 0, 4.25, 1.1875, 1.0, 4.359375]])
    assert bev_iou_matrix(a, b)[0, 0] == pytest.approx(3.0 / 4.25, abs=1e-9)
    assert bev_iou_matrix(b, a)[0, 0] == pytest.approx(3.0 / 4.25, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(a=box_strategy, b=box_strategy, dx=st.floats(-3, 3), dy=st.floats(-3, 3))
def test_iou_properties(a, b, dx, dy):
    a = np.array([a])
    b = np.array([b])
    b[0, :2] = a[0, :2] + [dx, dy]  # keep them close so overlaps happen often
    ab = bev_iou_matrix(a, b)[0, 0]
    ba = bev_iou_matrix(b, a)[0, 0]
    assert 0.0 <= ab <= 1.0
    assert ab == pytest.approx(ba, abs=1e-9)
    assert bev_iou_matrix(a, a)[0, 0] == pytest.approx(1.0, abs=1e-9)
    assert bev_iou_matrix(b, b)[0, 0] == pytest.approx(1.0, abs=1e-9)


# ------------------------------------------------------------------------------ NMS


def test_nms_keeps_higher_scoring_of_overlapping_and_non_overlapping():
    boxes = arr(box(x=0.0), box(x=1.0), box(x=20.0))  # IoU(0, 1) = 3 / 5 = 0.6
    scores = np.array([0.8, 0.9, 0.1])
    keep = rotated_nms(boxes, scores, iou_threshold=0.5)
    assert keep.dtype == np.int64
    assert keep.tolist() == [1, 2]
    # 0.6 is not above 0.7: nothing suppressed, order by descending score
    assert rotated_nms(boxes, scores, iou_threshold=0.7).tolist() == [1, 0, 2]
    assert rotated_nms(boxes, scores, iou_threshold=0.7, max_out=2).tolist() == [1, 0]
    assert rotated_nms(boxes, scores, iou_threshold=0.5, max_out=0).tolist() == []


def test_nms_suppression_is_greedy_not_transitive():
    # 0 overlaps 1 (0.6), 1 overlaps 2 (0.6), 0 and 2 IoU (4-2)/(4+2) = 1/3
    boxes = arr(box(x=0.0), box(x=1.0), box(x=2.0))
    scores = np.array([0.9, 0.8, 0.7])
    # 1 is suppressed by 0; 2 is only suppressed by 1, which was not kept
    assert rotated_nms(boxes, scores, 0.5).tolist() == [0, 2]


def test_nms_rotated_and_empty():
    boxes = arr(box(l=4, w=2), box(l=4, w=2, yaw=math.pi / 2))  # IoU 1/3
    assert rotated_nms(boxes, [0.5, 0.6], 0.3).tolist() == [1]
    assert rotated_nms(boxes, [0.5, 0.6], 0.4).tolist() == [1, 0]
    out = rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.5)
    assert out.dtype == np.int64 and out.shape == (0,)


def test_nms_validation():
    boxes = arr(box(), box(x=1))
    with pytest.raises(ValueError, match="scores"):
        rotated_nms(boxes, [0.5], 0.5)
    with pytest.raises(ValueError, match="scores"):
        rotated_nms(boxes, [0.5, np.nan], 0.5)
    with pytest.raises(ValueError, match="iou_threshold"):
        rotated_nms(boxes, [0.5, 0.4], 1.5)


# -------------------------------------------------------------------- points in boxes


def test_points_in_rotated_box():
    # centre (10, 5, 1), l=4, w=2, h=2, heading +y: occupies x in [9, 11], y in [3, 7], z in [0, 2]
    b = arr(box(x=10, y=5, z=1, l=4, w=2, h=2, yaw=math.pi / 2))
    pts = np.array(
        [
            [10.0, 6.5, 1.0],  # inside (outside if yaw were 0: y range [4, 6])
            [11.5, 5.0, 1.0],  # outside (inside if yaw were 0: x range [8, 12])
            [10.0, 5.0, 2.5],  # above the box
            [10.0, 5.0, 0.0],  # on the bottom face: inclusive
            [50.0, 50.0, 1.0],
        ]
    )
    assert points_in_boxes(pts, b).tolist() == [0, -1, -1, 0, -1]


def test_points_in_boxes_yaw_45_multiple_boxes_and_extra_columns():
    boxes = arr(
        box(x=0, y=0, z=0, l=4, w=2, h=2, yaw=math.pi / 4),
        box(x=20, y=0, z=0, l=2, w=2, h=2),
        box(x=20, y=0, z=0, l=4, w=4, h=2),  # contains box 1: lowest index wins
    )
    pts = np.array(
        [
            [1.0, 1.0, 0.0, 0.3],  # local (1.414, 0): inside box 0
            [1.0, -1.0, 0.0, 0.3],  # local (0, -1.414): outside (|y| > 1)
            [20.5, 0.5, 0.0, 0.9],  # inside boxes 1 and 2 -> 1
            [21.5, 1.5, 0.0, 0.9],  # inside box 2 only
        ]
    )
    assert points_in_boxes(pts, boxes).tolist() == [0, -1, 1, 2]


def test_points_in_boxes_empty():
    assert points_in_boxes(np.zeros((0, 3)), arr(box())).shape == (0,)
    assert points_in_boxes(np.ones((3, 3)), np.zeros((0, 7))).tolist() == [-1, -1, -1]


# ------------------------------------------------------------------------- validation


def test_validation_names_the_argument():
    with pytest.raises(ValueError, match="boxes_a"):
        bev_iou_matrix(np.zeros((2, 6)), arr(box()))
    with pytest.raises(ValueError, match="boxes_b"):
        bev_iou_matrix(arr(box()), arr(box(x=np.nan)))
    with pytest.raises(ValueError, match="boxes_b"):
        bev_iou_matrix(arr(box()), arr(box(l=0.0)))
    with pytest.raises(ValueError, match="boxes"):
        bev_corners(np.zeros(7))
    with pytest.raises(ValueError, match="points_xyz"):
        points_in_boxes(np.zeros((4, 2)), arr(box()))
    with pytest.raises(ValueError, match="points_xyz"):
        points_in_boxes(np.array([[0.0, np.inf, 0.0]]), arr(box()))
    with pytest.raises(ValueError, match="boxes"):
        points_in_boxes(np.zeros((4, 3)), np.zeros((1, 8)))


def test_module_does_not_import_torch():
    tree = ast.parse(Path(B.__file__).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert all(a.name.split(".")[0] != "torch" for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert (node.module or "").split(".")[0] != "torch"
    code = "import sys, stamp_deploy.geometry.boxes; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_nms_matches_bruteforce_greedy():
    rng = np.random.default_rng(3)
    centres = _random_boxes(rng, 30, spread=20.0)
    b = np.repeat(centres, 8, axis=0) + rng.normal(scale=0.3, size=(240, 7)) * [1, 1, 0, 0, 0, 0, 0.2]
    s = np.round(rng.uniform(size=240), 1)  # many ties: stable order decides
    m = bev_iou_matrix(b, b)
    for thr in (0.1, 0.5, 0.8):
        order = np.argsort(-s, kind="mergesort")
        suppressed = np.zeros(len(b), bool)
        ref = []
        for i in order:
            if not suppressed[i]:
                ref.append(i)
                suppressed |= m[i] > thr
        assert rotated_nms(b, s, thr).tolist() == ref
