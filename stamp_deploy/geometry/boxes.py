"""Oriented 3D boxes, their bird's-eye-view polygons and rotated IoU (numpy + shapely).

This module sits below both the model heads and the evaluation, and the
torch-free runtime imports it: it must never import torch.

Box convention
--------------
A set of boxes is an ``(N, 7)`` array ``[x, y, z, l, w, h, yaw]``:

* ``x, y, z``: box centre in metres (``z`` at half height), in a frame with
  x forward, y left, z up;
* ``l``: full length along the heading, ``w``: full width, ``h``: full height
  (metres, all strictly positive);
* ``yaw``: heading in radians, counter-clockwise about +z, measured from +x.

A point ``p`` is inside a box when, in the box frame (translate by the centre,
rotate by ``-yaw``), ``|x| <= l/2``, ``|y| <= w/2`` and ``|z| <= h/2``
(boundaries inclusive).

Every function validates its inputs and raises ``ValueError`` naming the
offending argument for a wrong shape or non-finite values. An empty set of
boxes may be given as ``(0, 7)`` or as any empty array (e.g. ``[]``).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely import STRtree

__all__ = [
    "bev_corners",
    "bev_polygons",
    "bev_iou_matrix",
    "rotated_nms",
    "points_in_boxes",
]


def _as_boxes(boxes, name: str = "boxes") -> np.ndarray:
    """Validated float64 ``(N, 7)`` copy of ``boxes``."""
    try:
        b = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, 7) array: {exc}") from None
    if b.size == 0:
        return np.zeros((0, 7), dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7) [x, y, z, l, w, h, yaw]; got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        bad = np.flatnonzero(~np.all(np.isfinite(b), axis=1))
        raise ValueError(f"{name} has non-finite values in rows {bad[:10].tolist()}")
    if np.any(b[:, 3:6] <= 0):
        bad = np.flatnonzero(np.any(b[:, 3:6] <= 0, axis=1))
        raise ValueError(f"{name} must have strictly positive l, w, h; rows {bad[:10].tolist()} do not")
    return b


def _corners(b: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """BEV corners of validated boxes, optionally relative to ``origin`` (2,)."""
    half_l = b[:, 3] / 2.0
    half_w = b[:, 4] / 2.0
    # front-left, rear-left, rear-right, front-right: counter-clockwise
    local_x = np.stack([half_l, -half_l, -half_l, half_l], axis=1)
    local_y = np.stack([half_w, half_w, -half_w, -half_w], axis=1)
    c = np.cos(b[:, 6])[:, None]
    s = np.sin(b[:, 6])[:, None]
    cx = b[:, 0:1] if origin is None else b[:, 0:1] - origin[0]
    cy = b[:, 1:2] if origin is None else b[:, 1:2] - origin[1]
    x = c * local_x - s * local_y + cx
    y = s * local_x + c * local_y + cy
    return np.stack([x, y], axis=-1)


def bev_corners(boxes) -> np.ndarray:
    """``(N, 4, 2)`` BEV corners ``(x, y)`` in counter-clockwise order.

    The order is front-left, rear-left, rear-right, front-right in the box
    frame (front = +heading, left = +y), which is counter-clockwise for any yaw.
    """
    return _corners(_as_boxes(boxes, "boxes"))


def _polygons(b: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    if len(b) == 0:
        return np.empty(0, dtype=object)
    return shapely.polygons(_corners(b, origin))


def bev_polygons(boxes) -> list:
    """BEV footprints of ``boxes`` as a list of ``shapely.Polygon`` (CCW exterior)."""
    return list(_polygons(_as_boxes(boxes, "boxes")))


def _iou_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse rotated BEV IoU of validated boxes: ``(ia, ib, iou)`` for the pairs that overlap.

    Coordinates are expressed relative to a common origin (the mean centre)
    before building polygons, which keeps the polygon clipping accurate for
    boxes far from the frame origin. Candidate pairs come from an STRtree
    query (bounding boxes, then an exact ``intersects`` test), so only
    touching pairs are clipped.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))
    if len(a) == 0 or len(b) == 0:
        return empty
    origin = np.concatenate([a[:, :2], b[:, :2]]).mean(axis=0)
    pa = _polygons(a, origin)
    pb = _polygons(b, origin)
    tree = STRtree(pb)
    ia, ib = tree.query(pa, predicate="intersects")
    if len(ia) == 0:
        return empty
    inter = shapely.area(shapely.intersection(pa[ia], pb[ib]))
    # GEOS's floating overlay can lose the whole intersection of boxes whose edges are collinear (one inside the
    # other, same width and heading); snap rounding on a 1 nm grid is robust to it, and those pairs are recomputed so
    redo = inter == 0.0
    if redo.any():
        inter[redo] = shapely.area(shapely.intersection(pa[ia[redo]], pb[ib[redo]], grid_size=1e-9))
    # polygon areas (not l * w) so that intersection and union use the same arithmetic
    area_a = shapely.area(pa)[ia]
    area_b = shapely.area(pb)[ib]
    union = area_a + area_b - inter
    iou = np.clip(inter / np.maximum(union, np.finfo(np.float64).tiny), 0.0, 1.0)
    return ia.astype(np.int64), ib.astype(np.int64), iou


def bev_iou_matrix(boxes_a, boxes_b) -> np.ndarray:
    """``(Na, Nb)`` float64 rotated BEV IoU: polygon intersection area / union area.

    Height is ignored. Pairs whose footprints do not intersect get 0. Empty
    inputs give an all-zero ``(Na, Nb)`` array (possibly with a zero dimension).
    """
    a = _as_boxes(boxes_a, "boxes_a")
    b = _as_boxes(boxes_b, "boxes_b")
    out = np.zeros((len(a), len(b)), dtype=np.float64)
    ia, ib, iou = _iou_pairs(a, b)
    out[ia, ib] = iou
    return out


def rotated_nms(boxes, scores, iou_threshold: float, max_out: int | None = None) -> np.ndarray:
    """Greedy non-maximum suppression by rotated BEV IoU.

    Boxes are visited in descending score order (stable: ties keep input
    order); a box is kept unless its IoU with an already kept box is strictly
    greater than ``iou_threshold``. Returns the int64 indices of the kept boxes
    in descending score order, at most ``max_out`` of them (``None``: no limit).
    Empty input returns an empty int64 array.
    """
    b = _as_boxes(boxes, "boxes")
    s = np.asarray(scores, dtype=np.float64)
    if s.size == 0 and len(b) == 0:
        return np.zeros(0, dtype=np.int64)
    if s.ndim != 1 or s.shape[0] != len(b):
        raise ValueError(f"scores must have shape ({len(b)},) to match boxes; got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores has non-finite values")
    thr = float(iou_threshold)
    if not (0.0 <= thr <= 1.0):
        raise ValueError(f"iou_threshold must be in [0, 1]; got {iou_threshold!r}")
    if max_out is not None:
        if int(max_out) != max_out or max_out < 0:
            raise ValueError(f"max_out must be a non-negative integer or None; got {max_out!r}")
        max_out = int(max_out)
    limit = len(b) if max_out is None else min(max_out, len(b))
    if limit == 0:
        return np.zeros(0, dtype=np.int64)

    order = np.argsort(-s, kind="mergesort")
    rank = np.empty(len(b), dtype=np.int64)
    rank[order] = np.arange(len(b))
    polys = _polygons(b, b[:, :2].mean(axis=0))
    areas = shapely.area(polys)
    # candidate neighbours (CSR by box index): footprints that intersect
    ia, ib = STRtree(polys).query(polys, predicate="intersects")
    srt = np.lexsort((ib, ia))
    ia, ib = ia[srt], ib[srt]
    starts = np.searchsorted(ia, np.arange(len(b) + 1))

    # IoUs are evaluated lazily, only between a kept box and the lower-ranked
    # candidates that are still alive, which is all the greedy pass needs.
    suppressed = np.zeros(len(b), dtype=bool)
    keep: list[int] = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(int(i))
        if len(keep) >= limit:
            break
        nb = ib[starts[i] : starts[i + 1]]
        nb = nb[(rank[nb] > rank[i]) & ~suppressed[nb]]
        if len(nb) == 0:
            continue
        inter = shapely.area(shapely.intersection(polys[i], polys[nb]))
        union = areas[i] + areas[nb] - inter
        iou = inter / np.maximum(union, np.finfo(np.float64).tiny)
        suppressed[nb[iou > thr]] = True
    return np.asarray(keep, dtype=np.int64)


def points_in_boxes(points_xyz, boxes) -> np.ndarray:
    """Index of the box containing each point, ``-1`` if none: ``(N_points,)`` int64.

    ``points_xyz`` is ``(M, >=3)``; only the first three columns (x, y, z) are
    used, so LiDAR points with intensity can be passed directly. Containment is
    3D with the box rotated about z, boundaries inclusive. A point inside
    several (overlapping) boxes gets the lowest box index.
    """
    try:
        p = np.asarray(points_xyz, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"points_xyz must be a numeric (M, >=3) array: {exc}") from None
    if p.ndim == 1 and p.size == 0:
        p = np.zeros((0, 3), dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points_xyz must have shape (M, >=3); got shape {p.shape}")
    if not np.all(np.isfinite(p[:, :3])):
        raise ValueError("points_xyz has non-finite x, y or z values")
    b = _as_boxes(boxes, "boxes")

    out = np.full(len(p), -1, dtype=np.int64)
    if len(p) == 0 or len(b) == 0:
        return out
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
    for k in range(len(b)):
        x, y, z, l, w, h, yaw = b[k]
        # cheap prefilter: z slab and the circumscribed square of the footprint
        cand = np.flatnonzero(
            (out < 0) & (np.abs(pz - z) <= h / 2.0) & (np.abs(px - x) <= radius[k]) & (np.abs(py - y) <= radius[k])
        )
        if len(cand) == 0:
            continue
        dx = px[cand] - x
        dy = py[cand] - y
        c, s = np.cos(yaw), np.sin(yaw)
        local_x = c * dx + s * dy
        local_y = -s * dx + c * dy
        inside = (np.abs(local_x) <= l / 2.0) & (np.abs(local_y) <= w / 2.0)
        out[cand[inside]] = k
    return out
