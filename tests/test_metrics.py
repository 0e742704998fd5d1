"""Hand-computed checks of stamp_deploy.metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stamp_deploy.metrics import (
    DetectionAccumulator,
    SegmentationAccumulator,
    average_precision,
    match_detections,
    voc_ap,
)


def box(x=0.0, y=0.0, l=4.0, w=2.0, yaw=0.0):
    return [x, y, 0.0, l, w, 1.5, yaw]


def arr(*bs):
    return np.array(bs, dtype=np.float64).reshape(-1, 7)


FAR = box(x=100.0, y=100.0)  # a false positive far from every ground truth


# ------------------------------------------------------------------------- building blocks


def test_voc_ap_hand():
    # precision 1, 0.5, 2/3 at recall 0.5, 0.5, 1 -> 0.5 * 1 + 0.5 * 2/3
    assert voc_ap([0.5, 0.5, 1.0], [1.0, 0.5, 2 / 3]) == pytest.approx(5 / 6)
    # interpolation: a later higher precision lifts the earlier recall step
    assert voc_ap([0.5, 1.0], [0.5, 1.0]) == pytest.approx(1.0)
    assert voc_ap([], []) == 0.0


def test_average_precision_edge_cases():
    assert math.isnan(average_precision(np.zeros(0, bool), np.zeros(0), 0))
    assert math.isnan(average_precision(np.array([False]), np.array([0.9]), 0))
    assert average_precision(np.zeros(0, bool), np.zeros(0), 3) == 0.0
    assert average_precision(np.array([False, False]), np.array([0.9, 0.8]), 2) == 0.0
    with pytest.raises(ValueError):
        average_precision(np.array([True, True]), np.array([0.9, 0.8]), 1)


def test_match_detections_picks_highest_iou_unmatched():
    gt = arr(box(x=0.0), box(x=1.0))
    # pred at x=0.9: IoU with gt0 = 3.1/4.9, with gt1 = 3.9/4.1 -> takes gt1
    # second pred at x=0.0 (lower score) then takes gt0
    tp = match_detections(arr(box(x=0.0), box(x=0.9)), [0.5, 0.9], gt, 0.5)
    assert tp.tolist() == [True, True]
    # with only gt1 present the lower-scored exact match is a false positive
    tp = match_detections(arr(box(x=1.0), box(x=0.9)), [0.5, 0.9], gt[1:], 0.5)
    assert tp.tolist() == [False, True]


# ------------------------------------------------------------------------- accumulator


def test_perfect_detector_ap_is_one():
    rng = np.random.default_rng(0)
    acc = DetectionAccumulator()
    n_gt = 0
    for f in range(4):
        gt = arr(*[box(x=12.0 * i, y=float(f), yaw=0.1 * i) for i in range(f + 1)])
        acc.add(gt.copy(), rng.uniform(0.1, 1.0, len(gt)), gt)
        n_gt += len(gt)
    res = acc.compute()
    assert set(res) == {"ap@0.3", "ap@0.5", "ap@0.7", "num_gt", "num_pred"}
    for t in ("ap@0.3", "ap@0.5", "ap@0.7"):
        assert res[t] == pytest.approx(1.0)
    assert res["num_gt"] == n_gt and res["num_pred"] == n_gt


def test_shift_crosses_thresholds_where_formula_says():
    # same-size axis-aligned boxes shifted by d along x: IoU = (l - d) / (l + d)
    # IoU >= t  <=>  d <= l (1 - t) / (1 + t)
    l = 4.0
    eps = 1e-3
    for t in (0.3, 0.5, 0.7):
        d_star = l * (1 - t) / (1 + t)  # 2.1538, 1.3333, 0.7059
        for d, expect_hit in ((d_star - eps, True), (d_star + eps, False)):
            acc = DetectionAccumulator()
            acc.add(arr(box(x=d, l=l)), [0.9], arr(box(l=l)))
            res = acc.compute()
            for t2 in (0.3, 0.5, 0.7):
                # a match at threshold t2 iff IoU(d) >= t2
                hit = (l - d) / (l + d) >= t2
                assert res[f"ap@{t2:g}"] == (1.0 if hit else 0.0)
            assert (res[f"ap@{t:g}"] == 1.0) == expect_hit


def test_duplicates_are_false_positives():
    gt = arr(box(x=0.0), box(x=20.0))
    pred = arr(box(x=0.0), box(x=0.1), box(x=20.0))
    acc = DetectionAccumulator()
    acc.add(pred, [0.9, 0.8, 0.7], gt)
    # ranks: TP, FP (duplicate), TP -> precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1
    # AP = 1/2 * 1 + 1/2 * 2/3 = 5/6
    res = acc.compute()
    for t in ("ap@0.3", "ap@0.5", "ap@0.7"):
        assert res[t] == pytest.approx(5 / 6)


def test_global_sort_across_frames():
    # frame A: 2 gt, two exact predictions with low scores 0.3 and 0.2
    # frame B: 1 gt, a false positive at 0.8 and an exact prediction at 0.1
    acc = DetectionAccumulator()
    gt_a = arr(box(x=0.0), box(x=20.0))
    acc.add(gt_a.copy(), [0.3, 0.2], gt_a)
    gt_b = arr(box(x=0.0))
    acc.add(arr(FAR, box(x=0.0)), [0.8, 0.1], gt_b)
    # global order: FP .8, TP .3, TP .2, TP .1
    #   precision 0, 1/2, 2/3, 3/4 at recall 0, 1/3, 2/3, 1 -> interpolated 3/4 throughout
    #   AP = 3/4
    res = acc.compute()
    assert res["ap@0.5"] == pytest.approx(0.75)
    assert res["num_gt"] == 3 and res["num_pred"] == 4
    # per-frame sorting (concatenate frame A's ranks, then frame B's: TP TP FP TP)
    # would give 1/3 + 1/3 + 1/3 * 3/4 = 11/12 instead
    tp, _ = acc.detections(0.5)
    per_frame = average_precision(tp, -np.arange(len(tp), dtype=float), 3)
    assert per_frame == pytest.approx(11 / 12)
    assert res["ap@0.5"] != pytest.approx(per_frame)


def test_no_predictions_gives_zero():
    acc = DetectionAccumulator()
    acc.add(np.zeros((0, 7)), np.zeros(0), arr(box()))
    acc.add([], [], arr(box(x=30.0)))
    res = acc.compute()
    assert res == {"ap@0.3": 0.0, "ap@0.5": 0.0, "ap@0.7": 0.0, "num_gt": 2, "num_pred": 0}


def test_no_ground_truth_gives_nan():
    acc = DetectionAccumulator()
    acc.add(arr(box()), [0.5], np.zeros((0, 7)))
    res = acc.compute()
    assert all(math.isnan(res[k]) for k in ("ap@0.3", "ap@0.5", "ap@0.7"))
    assert res["num_gt"] == 0 and res["num_pred"] == 1
    empty = DetectionAccumulator().compute()
    assert math.isnan(empty["ap@0.5"]) and empty["num_pred"] == 0


def test_frames_without_gt_still_contribute_false_positives():
    acc = DetectionAccumulator(iou_thresholds=(0.5,))
    acc.add(arr(box()), [0.5], arr(box()))
    acc.add(arr(box()), [0.9], np.zeros((0, 7)))
    # FP .9, TP .5: precision 0, 1/2 at recall 0, 1 -> AP 1/2
    assert acc.compute() == {"ap@0.5": pytest.approx(0.5), "num_gt": 1, "num_pred": 2}


def test_detection_validation():
    acc = DetectionAccumulator()
    with pytest.raises(ValueError, match="pred_scores"):
        acc.add(arr(box(), box()), [0.5], arr(box()))
    with pytest.raises(ValueError, match="pred_scores"):
        acc.add(arr(box()), [np.nan], arr(box()))
    with pytest.raises(ValueError, match="pred_boxes"):
        acc.add(np.zeros((1, 5)), [0.5], arr(box()))
    with pytest.raises(ValueError, match="gt_boxes"):
        acc.add(arr(box()), [0.5], np.zeros((1, 8)))
    with pytest.raises(ValueError):
        DetectionAccumulator(iou_thresholds=(0.0,))
    assert acc.num_frames == 0  # failed adds leave no trace


# ------------------------------------------------------------------------ segmentation


GT = np.array(
    [
        [1, 1, 0, 0],
        [1, 1, 0, 0],
        [2, 2, 0, 0],
        [0, 0, 0, 0],
    ]
)
PRED = np.array(
    [
        [1, 1, 1, 0],
        [1, 0, 0, 0],
        [2, 0, 0, 0],
        [0, 0, 0, 0],
    ]
)
# class 0: TP 9, FP 2 ((1,1), (2,1)), FN 1 ((0,2)) -> 9/12
# class 1: TP 3, FP 1 ((0,2)), FN 1 ((1,1))       -> 3/5
# class 2: TP 1, FP 0, FN 1 ((2,1))               -> 1/2
# class 3: never present, never predicted          -> NaN


def test_segmentation_hand_4x4_with_empty_class():
    acc = SegmentationAccumulator(4, {1: "road", 2: "lane", 3: "vehicle"})
    acc.add(PRED, GT)
    res = acc.compute()
    assert set(res) == {"iou/road", "iou/lane", "iou/vehicle", "miou"}
    assert res["iou/road"] == pytest.approx(0.6)
    assert res["iou/lane"] == pytest.approx(0.5)
    assert math.isnan(res["iou/vehicle"])
    assert res["miou"] == pytest.approx(0.55)


def test_segmentation_all_class_names_include_background():
    acc = SegmentationAccumulator(4, ["background", "road", "lane", "vehicle"])
    acc.add(PRED, GT)
    res = acc.compute()
    assert res["iou/background"] == pytest.approx(0.75)
    assert res["miou"] == pytest.approx((0.75 + 0.6 + 0.5) / 3)
    np.testing.assert_array_equal(acc.tp, [9, 3, 1, 0])
    np.testing.assert_array_equal(acc.fp, [2, 1, 0, 0])
    np.testing.assert_array_equal(acc.fn, [1, 1, 1, 0])


def test_segmentation_indexes_by_class_id_not_position():
    # class 1 absent from the whole split: class 2's IoU must stay under "lane"
    acc = SegmentationAccumulator(3, {1: "road", 2: "lane"})
    gt = np.array([[0, 2], [2, 0]])
    pred = np.array([[0, 2], [0, 0]])
    acc.add(pred, gt)
    res = acc.compute()
    assert math.isnan(res["iou/road"])
    assert res["iou/lane"] == pytest.approx(0.5)
    assert res["miou"] == pytest.approx(0.5)


def test_segmentation_accumulates_over_split_not_per_frame():
    acc = SegmentationAccumulator(2, {1: "vehicle"})
    acc.add(np.array([[1, 0], [0, 0]]), np.array([[1, 0], [0, 0]]))  # frame IoU 1
    acc.add(np.array([[1, 1], [1, 1]]), np.array([[1, 0], [0, 0]]))  # frame IoU 1/4
    # split: TP 2, FP 3, FN 0 -> 2/5 (a per-frame mean would be 0.625)
    assert acc.compute()["iou/vehicle"] == pytest.approx(0.4)


def test_segmentation_ignore_index():
    acc = SegmentationAccumulator(2, {1: "vehicle"}, ignore_index=255)
    gt = np.array([[1, 255], [0, 255]])
    pred = np.array([[1, 1], [1, 1]])
    acc.add(pred, gt)
    # ignored pixels dropped: TP 1 (0,0), FP 1 (1,0) -> 1/2
    assert acc.compute()["iou/vehicle"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="ignore_index"):
        SegmentationAccumulator(2, {1: "vehicle"}, ignore_index=0)


def test_segmentation_all_empty_gives_nan_miou():
    acc = SegmentationAccumulator(2, {1: "vehicle"})
    acc.add(np.zeros((3, 3), np.int64), np.zeros((3, 3), np.int64))
    res = acc.compute()
    assert math.isnan(res["iou/vehicle"]) and math.isnan(res["miou"])


def test_segmentation_masks_overlapping_classes():
    acc = SegmentationAccumulator(3, ["road", "lane", "vehicle"])
    gt = np.zeros((3, 2, 2), bool)
    pred = np.zeros((3, 2, 2), bool)
    gt[0] = True  # road everywhere
    gt[1, 0, 0] = True  # lane painted on the road
    pred[0] = [[True, True], [True, False]]  # road: TP 3, FN 1 -> 3/4
    pred[1] = [[True, True], [False, False]]  # lane: TP 1, FP 1 -> 1/2
    acc.add_masks(pred, gt)
    res = acc.compute()
    assert res["iou/road"] == pytest.approx(0.75)
    assert res["iou/lane"] == pytest.approx(0.5)
    assert math.isnan(res["iou/vehicle"])
    assert res["miou"] == pytest.approx(0.625)
    # valid mask drops the bottom row: road TP 2 -> 1; lane TP 1, FP 1 -> 1/2
    acc2 = SegmentationAccumulator(3, ["road", "lane", "vehicle"])
    acc2.add_masks(pred[None], gt[None], valid=np.array([[True, True], [False, False]]))
    assert acc2.compute()["iou/road"] == pytest.approx(1.0)
    assert acc2.compute()["iou/lane"] == pytest.approx(0.5)


def test_segmentation_validation():
    acc = SegmentationAccumulator(3, ["a", "b", "c"])
    with pytest.raises(ValueError, match="shape"):
        acc.add(np.zeros((4, 4), np.int64), np.zeros((4, 5), np.int64))
    with pytest.raises(ValueError, match="dtype"):
        acc.add(np.zeros((4, 4), np.float32), np.zeros((4, 4), np.int64))
    with pytest.raises(ValueError, match="add_masks"):
        acc.add(np.zeros((4, 4), bool), np.zeros((4, 4), bool))
    with pytest.raises(ValueError, match="outside"):
        acc.add(np.full((2, 2), 3), np.zeros((2, 2), np.int64))
    with pytest.raises(ValueError, match="outside"):
        acc.add(np.zeros((2, 2), np.int64), np.full((2, 2), -1))
    with pytest.raises(ValueError, match="dtype"):
        acc.add_masks(np.zeros((3, 2, 2), np.uint8), np.zeros((3, 2, 2), bool))
    with pytest.raises(ValueError, match="K = 3"):
        acc.add_masks(np.zeros((2, 2, 2), bool), np.zeros((2, 2, 2), bool))
    with pytest.raises(ValueError, match="shape"):
        acc.add_masks(np.zeros((3, 2, 2), bool), np.zeros((3, 2, 3), bool))
    with pytest.raises(ValueError, match="class_names"):
        SegmentationAccumulator(3, ["a", "b"])
    with pytest.raises(ValueError, match="class_names"):
        SegmentationAccumulator(3, {5: "x"})
    assert acc.tp.sum() == 0 and acc.fp.sum() == 0 and acc.fn.sum() == 0


def test_row_difference_compares_metrics_not_counts():
    from stamp_deploy.evaluate.report import row_difference

    block = {"a": {"ap@0.5": 0.800, "num_gt": 900, "num_pred": 1500}, "b": {"miou": 0.700}}
    other = {"a": {"ap@0.5": 0.803, "num_gt": 900, "num_pred": 1219}, "b": {"miou": 0.699}}
    d = row_difference({"sigma=0.0": {"STAMP": block, "STAMP (onnxruntime)": other}}, "STAMP", "STAMP (onnxruntime)")
    assert d["max_abs_difference"] == pytest.approx(0.003) and "a ap@0.5" in d["where"]
    nan = {"sigma=0.0": {"x": {"a": {"ap@0.5": float("nan")}}, "y": {"a": {"ap@0.5": 0.5}}}}
    assert row_difference(nan, "x", "y")["max_abs_difference"] == float("inf")
