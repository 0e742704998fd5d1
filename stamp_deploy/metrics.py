"""Detection AP and segmentation IoU over a whole evaluation split (numpy only).

Detection (docs/design.md, section Metrics)
-------------------------------------------
Boxes are ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (see
:mod:`stamp_deploy.geometry.boxes`); overlap is the rotated BEV IoU of their
footprints. For every IoU threshold and every frame, predictions are visited
in descending score order (stable) and each is matched to the *unmatched*
ground truth with the highest IoU ``>= threshold`` (ties: lowest ground-truth
index). A matched ground truth is removed, so a duplicate detection of an
already matched object is a false positive. All detections of all frames are
then sorted *globally* by score (stable mergesort; ties keep the order in which
frames were added) to build the cumulative TP / FP counts, and

* ``precision_k = TP_k / (TP_k + FP_k)``, ``recall_k = TP_k / num_gt``;
* AP is the VOC all-point interpolated area: precision is made monotonically
  non-increasing from the right (``p(r) = max_{r' >= r} p(r')``) and summed
  over the recall steps, ``AP = sum_k (r_k - r_{k-1}) * p_interp(r_k)``.

Edge cases (by definition, not by accident):

* no ground truth over the whole split (``num_gt == 0``): AP is ``NaN`` for
  every threshold, with or without predictions (recall is undefined);
* ground truth but no predictions: AP is ``0.0``.

Which ground truth to pass (union of objects visible to any collaborating
agent, inside the evaluated range) is the caller's business.

Segmentation
------------
Per-class IoU ``TP / (TP + FP + FN)`` where the counts are accumulated over
the whole split (not a per-frame average), indexed by class id. Two inputs:

* :meth:`SegmentationAccumulator.add`: integer class-id maps of identical
  shape (one class per pixel, e.g. ``0`` background, ``1`` vehicle);
* :meth:`SegmentationAccumulator.add_masks`: boolean per-class masks
  ``(K, H, W)`` (or ``(B, K, H, W)``), channel ``k`` = class id ``k``, for
  multi-label rasters where classes overlap (road and lane).

A class with ``TP + FP + FN == 0`` over the whole split (never predicted and
never present) has IoU ``NaN`` and is excluded from ``miou``; if every reported
class is empty, ``miou`` is ``NaN``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from .geometry.boxes import _as_boxes, bev_iou_matrix

__all__ = [
    "voc_ap",
    "average_precision",
    "match_detections",
    "DetectionAccumulator",
    "SegmentationAccumulator",
]


# --------------------------------------------------------------------------- detection


def voc_ap(recall, precision) -> float:
    """VOC all-point interpolated AP of a precision/recall curve.

    ``recall`` and ``precision`` are the per-rank values of detections sorted
    by descending score (recall non-decreasing). Precision is made
    non-increasing from the right and integrated over the recall steps.
    Empty curves give ``0.0``.
    """
    r = np.asarray(recall, dtype=np.float64).ravel()
    p = np.asarray(precision, dtype=np.float64).ravel()
    if r.shape != p.shape:
        raise ValueError(f"recall and precision must have the same length; got {r.shape} and {p.shape}")
    if r.size == 0:
        return 0.0
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(p))):
        raise ValueError("recall and precision must be finite")
    mrec = np.concatenate([[0.0], r, [1.0]])
    mpre = np.concatenate([[0.0], p, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def average_precision(tp, scores, num_gt: int) -> float:
    """AP of a pooled set of detections.

    ``tp`` is a boolean (or 0/1) array, one entry per detection, ``True`` for a
    true positive and ``False`` for a false positive; ``scores`` the matching
    confidences. Detections are sorted by descending score with a stable
    mergesort (ties keep the given order), then :func:`voc_ap` is applied.
    ``num_gt == 0`` gives ``NaN``; ``num_gt > 0`` with no detections ``0.0``.
    """
    t = np.asarray(tp)
    s = np.asarray(scores, dtype=np.float64)
    if t.ndim != 1 or s.ndim != 1 or t.shape != s.shape:
        raise ValueError(f"tp and scores must be 1-D of the same length; got {t.shape} and {s.shape}")
    if t.dtype != bool:
        if t.size and not np.all((t == 0) | (t == 1)):
            raise ValueError("tp must be boolean (or 0/1)")
        t = t.astype(bool)
    if not np.all(np.isfinite(s)):
        raise ValueError("scores has non-finite values")
    if int(num_gt) != num_gt or num_gt < 0:
        raise ValueError(f"num_gt must be a non-negative integer; got {num_gt!r}")
    if num_gt == 0:
        return math.nan
    if t.size == 0:
        return 0.0
    if int(t.sum()) > num_gt:
        raise ValueError(f"more true positives ({int(t.sum())}) than ground truth objects ({num_gt})")
    order = np.argsort(-s, kind="mergesort")
    t = t[order]
    ctp = np.cumsum(t, dtype=np.float64)
    cfp = np.cumsum(~t, dtype=np.float64)
    recall = ctp / float(num_gt)
    precision = ctp / (ctp + cfp)
    return voc_ap(recall, precision)


def _greedy_match(iou: np.ndarray, order: np.ndarray, threshold: float) -> np.ndarray:
    """TP flags (in prediction index order) of greedy matching on an IoU matrix."""
    n_pred, n_gt = iou.shape
    tp = np.zeros(n_pred, dtype=bool)
    if n_pred == 0 or n_gt == 0:
        return tp
    available = np.ones(n_gt, dtype=bool)
    for i in order:
        cand = np.where(available & (iou[i] >= threshold), iou[i], -1.0)
        j = int(np.argmax(cand))  # first maximum: lowest gt index on ties
        if cand[j] >= 0.0:
            tp[i] = True
            available[j] = False
    return tp


def _check_threshold(t) -> float:
    t = float(t)
    if not (0.0 < t <= 1.0):
        raise ValueError(f"IoU thresholds must be in (0, 1]; got {t!r}")
    return t


def _as_scores(scores, n: int) -> np.ndarray:
    try:
        s = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"pred_scores must be a numeric (N,) array: {exc}") from None
    if s.size == 0 and n == 0:
        return np.zeros(0, dtype=np.float64)
    if s.ndim != 1 or s.shape[0] != n:
        raise ValueError(f"pred_scores must have shape ({n},) to match pred_boxes; got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("pred_scores has non-finite values")
    return s


def match_detections(pred_boxes, pred_scores, gt_boxes, iou_threshold: float) -> np.ndarray:
    """Greedy matching of one frame: boolean TP flag per prediction (input order).

    Predictions are visited in descending score order (stable); each takes the
    unmatched ground truth with the highest rotated BEV IoU ``>= iou_threshold``
    and removes it. Unmatched predictions are false positives.
    """
    pred = _as_boxes(pred_boxes, "pred_boxes")
    gt = _as_boxes(gt_boxes, "gt_boxes")
    s = _as_scores(pred_scores, len(pred))
    thr = _check_threshold(iou_threshold)
    return _greedy_match(bev_iou_matrix(pred, gt), np.argsort(-s, kind="mergesort"), thr)


class DetectionAccumulator:
    """Accumulates frames and computes AP at several BEV IoU thresholds.

    >>> acc = DetectionAccumulator()
    >>> acc.add(pred_boxes, pred_scores, gt_boxes)   # once per frame
    >>> acc.compute()
    {'ap@0.3': ..., 'ap@0.5': ..., 'ap@0.7': ..., 'num_gt': ..., 'num_pred': ...}

    The AP keys are ``f"ap@{threshold:g}"``. See the module docstring for the
    matching rule, the global sort and the edge cases (no ground truth: NaN;
    no predictions: 0.0).
    """

    def __init__(self, iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7)):
        thresholds = tuple(_check_threshold(t) for t in iou_thresholds)
        if not thresholds:
            raise ValueError("iou_thresholds must not be empty")
        if len(set(thresholds)) != len(thresholds):
            raise ValueError(f"iou_thresholds must be distinct; got {thresholds}")
        self.iou_thresholds = thresholds
        self.reset()

    def reset(self) -> None:
        """Forget every frame added so far."""
        self._scores: list[np.ndarray] = []
        self._tp: dict[float, list[np.ndarray]] = {t: [] for t in self.iou_thresholds}
        self.num_gt = 0
        self.num_pred = 0
        self.num_frames = 0

    def add(self, pred_boxes, pred_scores, gt_boxes) -> None:
        """Add one frame: ``(N, 7)`` predictions, ``(N,)`` scores, ``(M, 7)`` ground truth."""
        pred = _as_boxes(pred_boxes, "pred_boxes")
        gt = _as_boxes(gt_boxes, "gt_boxes")
        s = _as_scores(pred_scores, len(pred))
        iou = bev_iou_matrix(pred, gt)
        order = np.argsort(-s, kind="mergesort")
        for t in self.iou_thresholds:
            self._tp[t].append(_greedy_match(iou, order, t))
        self._scores.append(s)
        self.num_gt += len(gt)
        self.num_pred += len(pred)
        self.num_frames += 1

    def detections(self, iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Pooled ``(tp, scores)`` of all frames (frame order) at one of the thresholds."""
        t = _check_threshold(iou_threshold)
        if t not in self._tp:
            raise ValueError(f"iou_threshold {t} is not one of {self.iou_thresholds}")
        if not self._scores:
            return np.zeros(0, dtype=bool), np.zeros(0, dtype=np.float64)
        return np.concatenate(self._tp[t]), np.concatenate(self._scores)

    def compute(self) -> dict:
        """``{"ap@<t>": float, ..., "num_gt": int, "num_pred": int}``."""
        out: dict = {}
        for t in self.iou_thresholds:
            tp, scores = self.detections(t)
            out[f"ap@{t:g}"] = average_precision(tp, scores, self.num_gt)
        out["num_gt"] = int(self.num_gt)
        out["num_pred"] = int(self.num_pred)
        return out


# ------------------------------------------------------------------------ segmentation


class SegmentationAccumulator:
    """Per-class IoU ``TP / (TP + FP + FN)`` accumulated over a whole split.

    Parameters
    ----------
    num_classes:
        Number of class ids ``0 .. num_classes - 1``; for :meth:`add_masks`
        also the number of mask channels ``K``.
    class_names:
        Either a sequence of ``num_classes`` names (every class id is
        reported, e.g. ``["background", "vehicle"]``) or a mapping
        ``{class_id: name}`` of the ids to report (e.g. ``{1: "vehicle"}`` to
        leave the background out of the report and the mean). Names must be
        distinct.
    ignore_index:
        Optional ground-truth label (for :meth:`add`) whose pixels are left
        out of every count, e.g. ``255``. It must not be a valid class id.

    ``compute()`` returns ``{"iou/<name>": float, ..., "miou": float}``; an
    empty class (``TP + FP + FN == 0`` over the split) gets ``NaN`` and is
    excluded from ``miou``.
    """

    def __init__(self, num_classes: int, class_names, ignore_index: int | None = None):
        if int(num_classes) != num_classes or num_classes < 1:
            raise ValueError(f"num_classes must be a positive integer; got {num_classes!r}")
        self.num_classes = int(num_classes)
        if isinstance(class_names, Mapping):
            names = {}
            for cid, name in class_names.items():
                if isinstance(cid, bool) or int(cid) != cid or not (0 <= cid < self.num_classes):
                    raise ValueError(f"class_names key {cid!r} is not a class id in [0, {self.num_classes})")
                names[int(cid)] = str(name)
            if not names:
                raise ValueError("class_names must name at least one class")
        elif isinstance(class_names, Sequence) and not isinstance(class_names, str):
            if len(class_names) != self.num_classes:
                raise ValueError(
                    f"class_names has {len(class_names)} names for {self.num_classes} classes; "
                    "pass one name per class id, or a {class_id: name} mapping"
                )
            names = {i: str(n) for i, n in enumerate(class_names)}
        else:
            raise ValueError("class_names must be a sequence of names or a {class_id: name} mapping")
        if len(set(names.values())) != len(names):
            raise ValueError(f"class_names must be distinct; got {list(names.values())}")
        self.class_names: dict[int, str] = dict(sorted(names.items()))
        if ignore_index is not None:
            if isinstance(ignore_index, bool) or int(ignore_index) != ignore_index:
                raise ValueError(f"ignore_index must be an integer or None; got {ignore_index!r}")
            ignore_index = int(ignore_index)
            if 0 <= ignore_index < self.num_classes:
                raise ValueError(
                    f"ignore_index {ignore_index} is a valid class id; to leave a class out of the "
                    "report use a {class_id: name} mapping for class_names"
                )
        self.ignore_index = ignore_index
        self.reset()

    def reset(self) -> None:
        """Zero the counts."""
        self.tp = np.zeros(self.num_classes, dtype=np.int64)
        self.fp = np.zeros(self.num_classes, dtype=np.int64)
        self.fn = np.zeros(self.num_classes, dtype=np.int64)

    def add(self, pred_labels, gt_labels) -> None:
        """Add integer class-id maps of identical shape (any shape, e.g. ``(H, W)``).

        Every prediction must be a class id in ``[0, num_classes)``; so must
        every ground-truth pixel except those equal to ``ignore_index``, which
        are skipped.
        """
        pred = np.asarray(pred_labels)
        gt = np.asarray(gt_labels)
        for name, arr in (("pred_labels", pred), ("gt_labels", gt)):
            if arr.dtype == bool or arr.dtype.kind not in "iu":
                raise ValueError(
                    f"{name} must be an integer class-id map; got dtype {arr.dtype}"
                    + (" (use add_masks for boolean per-class masks)" if arr.dtype == bool else "")
                )
        if pred.shape != gt.shape:
            raise ValueError(f"pred_labels shape {pred.shape} != gt_labels shape {gt.shape}")
        pred = pred.ravel().astype(np.int64)
        gt = gt.ravel().astype(np.int64)
        if pred.size and (pred.min() < 0 or pred.max() >= self.num_classes):
            raise ValueError(f"pred_labels has values outside [0, {self.num_classes})")
        if self.ignore_index is not None:
            keep = gt != self.ignore_index
            pred, gt = pred[keep], gt[keep]
        if gt.size and (gt.min() < 0 or gt.max() >= self.num_classes):
            raise ValueError(
                f"gt_labels has values outside [0, {self.num_classes})"
                + ("" if self.ignore_index is None else f" other than ignore_index {self.ignore_index}")
            )
        k = self.num_classes
        conf = np.bincount(gt * k + pred, minlength=k * k).reshape(k, k)  # rows gt, cols pred
        diag = np.diag(conf)
        self.tp += diag
        self.fp += conf.sum(axis=0) - diag
        self.fn += conf.sum(axis=1) - diag

    def add_masks(self, pred_masks, gt_masks, valid=None) -> None:
        """Add boolean per-class masks ``(K, H, W)`` or ``(B, K, H, W)``; channel k = class id k.

        Classes may overlap (road and lane). ``valid`` is an optional boolean
        ``(H, W)`` (or ``(B, H, W)``) mask of the pixels to count.
        """
        pred = np.asarray(pred_masks)
        gt = np.asarray(gt_masks)
        for name, arr in (("pred_masks", pred), ("gt_masks", gt)):
            if arr.dtype != bool:
                raise ValueError(f"{name} must be boolean per-class masks; got dtype {arr.dtype}")
            if arr.ndim not in (3, 4) or arr.shape[-3] != self.num_classes:
                raise ValueError(
                    f"{name} must have shape (K, H, W) or (B, K, H, W) with K = {self.num_classes}; "
                    f"got shape {arr.shape}"
                )
        if pred.shape != gt.shape:
            raise ValueError(f"pred_masks shape {pred.shape} != gt_masks shape {gt.shape}")
        if pred.ndim == 3:
            pred, gt = pred[None], gt[None]
        if valid is not None:
            v = np.asarray(valid)
            if v.dtype != bool:
                raise ValueError(f"valid must be a boolean mask; got dtype {v.dtype}")
            expect = (pred.shape[0],) + pred.shape[2:]
            if v.shape == pred.shape[2:]:
                v = np.broadcast_to(v, expect)
            if v.shape != expect:
                raise ValueError(f"valid must have shape {pred.shape[2:]} or {expect}; got {v.shape}")
            v = v[:, None]
            pred = pred & v
            gt = gt & v
        axes = (0, 2, 3)
        self.tp += np.sum(pred & gt, axis=axes, dtype=np.int64)
        self.fp += np.sum(pred & ~gt, axis=axes, dtype=np.int64)
        self.fn += np.sum(~pred & gt, axis=axes, dtype=np.int64)

    def iou_per_class(self) -> np.ndarray:
        """``(num_classes,)`` IoU by class id; ``NaN`` where ``TP + FP + FN == 0``."""
        denom = self.tp + self.fp + self.fn
        out = np.full(self.num_classes, np.nan, dtype=np.float64)
        nz = denom > 0
        out[nz] = self.tp[nz] / denom[nz]
        return out

    def compute(self) -> dict:
        """``{"iou/<name>": float, ..., "miou": float}`` over the reported classes."""
        iou = self.iou_per_class()
        out: dict = {f"iou/{name}": float(iou[cid]) for cid, name in self.class_names.items()}
        vals = np.array([iou[cid] for cid in self.class_names])
        present = vals[~np.isnan(vals)]
        out["miou"] = float(present.mean()) if present.size else math.nan
        return out
