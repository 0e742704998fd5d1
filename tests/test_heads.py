"""Task heads: shapes, target encoding/decoding round trip, overfitting, segmentation labels and metric."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stamp_deploy.metrics import DetectionAccumulator, SegmentationAccumulator
from stamp_deploy.models.heads import (
    HEADS,
    REG_CHANNELS,
    DetectionHead,
    DynamicSegmentationHead,
    StaticSegmentationHead,
    build_head,
)
from stamp_deploy.spec import FeatureSpec
from stamp_deploy.world.labels import bev_dynamic, bev_static, visible_boxes
from stamp_deploy.world.simulate import simulate_scene

SPEC = FeatureSpec.square(16, 64, 32.0)


@pytest.fixture(scope="module")
def scenes(small_world):
    return [simulate_scene(seed, small_world) for seed in (11, 12)]


def test_registry():
    assert set(HEADS) == {"detection", "static_seg", "dynamic_seg"}
    assert isinstance(build_head("detection", SPEC), DetectionHead)
    static = build_head("static_seg", SPEC)
    dynamic = build_head("dynamic_seg", SPEC)
    assert isinstance(static, StaticSegmentationHead) and static.classes == ("background", "road", "lane")
    assert isinstance(dynamic, DynamicSegmentationHead) and dynamic.classes == ("background", "vehicle")
    assert (build_head("detection", SPEC).main_metric, static.main_metric, dynamic.main_metric) == (
        "ap@0.5",
        "miou",
        "iou/vehicle",
    )
    with pytest.raises(ValueError, match="unknown head"):
        build_head("tracking", SPEC)
    with pytest.raises(ValueError):
        build_head("detection", SPEC, stride=4)


@pytest.mark.parametrize("stride", [1, 2])
def test_detection_shapes(stride):
    head = DetectionHead(SPEC, stride=stride)
    out = head(torch.randn(2, 16, 64, 64))
    ho = 64 // stride
    assert out["heatmap"].shape == (2, 1, ho, ho)
    assert out["reg"].shape == (2, len(REG_CHANNELS), ho, ho)
    with pytest.raises(ValueError):
        head(torch.randn(2, 8, 64, 64))


def _perfect_output(targets):
    return {"heatmap": torch.logit(targets["heatmap"].clamp(1e-4, 1 - 1e-4)), "reg": targets["reg"].clone()}


@pytest.mark.parametrize("stride", [1, 2])
def test_detection_encode_decode_round_trip(scenes, stride):
    head = DetectionHead(SPEC, stride=stride)
    egos = [0, 1]
    targets = head.targets(scenes, egos)
    ho = 64 // stride
    assert targets["heatmap"].shape == (2, 1, ho, ho) and targets["reg_weight"].shape == (2, 1, ho, ho)
    n_gt = [len(visible_boxes(s, e, SPEC)[0]) for s, e in zip(scenes, egos)]
    assert sum(n_gt) > 0
    assert [int((targets["heatmap"][i] == 1).sum()) for i in range(2)] == n_gt
    output = _perfect_output(targets)
    _, parts = head.loss(output, targets)
    assert parts["reg"] == pytest.approx(0.0, abs=1e-6)
    preds = head.predict(output)
    assert len(preds) == 2
    for boxes, scores in preds:
        assert boxes.ndim == 2 and boxes.shape[1] == 7 and scores.shape == (len(boxes),)
        assert np.all(np.diff(scores) <= 0)
    acc = head.metric()
    assert isinstance(acc, DetectionAccumulator)
    head.update_metric(acc, preds, scenes, egos)
    result = acc.compute()
    assert result["num_gt"] == sum(n_gt)
    assert result[head.main_metric] >= 0.95
    assert result["ap@0.7"] >= 0.95


def test_detection_decoded_boxes_match_gt_geometry(scenes):
    head = DetectionHead(SPEC)
    gt = visible_boxes(scenes[0], 0, SPEC)[0]
    boxes, _ = head.predict(_perfect_output(head.encode_boxes([gt])))[0]
    assert len(boxes) == len(gt)
    order_p = np.lexsort((boxes[:, 1], boxes[:, 0]))
    order_g = np.lexsort((gt[:, 1], gt[:, 0]))
    np.testing.assert_allclose(boxes[order_p, :6], gt[order_g, :6], atol=1e-4)
    # heading modulo 180 degrees (yaw_period = pi)
    d = np.mod(boxes[order_p, 6] - gt[order_g, 6] + math.pi / 2, math.pi) - math.pi / 2
    np.testing.assert_allclose(d, 0.0, atol=1e-4)


def test_detection_empty_prediction():
    head = DetectionHead(SPEC)
    out = {"heatmap": torch.full((1, 1, 64, 64), -20.0), "reg": torch.zeros(1, 8, 64, 64)}
    ((boxes, scores),) = head.predict(out)
    assert boxes.shape == (0, 7) and scores.shape == (0,)
    targets = head.encode_boxes([np.zeros((0, 7))])
    loss, parts = head.loss(out, targets)
    assert torch.isfinite(loss) and parts["reg"] == 0.0


def _footprints(boxes, spec):
    """(H, W) float raster of box footprints: a stand-in for a trained encoder's feature."""
    xs, ys = spec.cell_centers()
    gx, gy = np.meshgrid(np.asarray(xs), np.asarray(ys), indexing="ij")
    occ = np.zeros(gx.shape, np.float32)
    for x, y, _z, l, w, _h, yaw in boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * (gx - x) + s * (gy - y), -s * (gx - x) + c * (gy - y)
        occ[(np.abs(u) <= l / 2) & (np.abs(v) <= w / 2)] = 1.0
    return occ


def test_detection_head_overfits(scenes):
    torch.manual_seed(0)
    head = DetectionHead(SPEC)
    egos = [0, 0]
    targets = head.targets(scenes, egos)
    feature = torch.randn(2, 16, 64, 64) * 0.1
    for i, (s, e) in enumerate(zip(scenes, egos)):
        feature[i, 0] += torch.from_numpy(_footprints(visible_boxes(s, e, SPEC)[0], SPEC))
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss, _ = head.loss(head(feature), targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
    with torch.no_grad():
        preds = head.predict(head(feature))
    acc = head.metric()
    head.update_metric(acc, preds, scenes, egos)
    assert acc.compute()["ap@0.5"] > 0.5


@pytest.mark.parametrize("task,labeller", [("static_seg", bev_static), ("dynamic_seg", bev_dynamic)])
@pytest.mark.parametrize("scale", [1, 2])
def test_segmentation_targets_and_perfect_prediction(scenes, task, labeller, scale):
    head = build_head(task, SPEC, label_scale=scale)
    egos = [0, 1]
    label_spec = FeatureSpec(1, 64 * scale, 64 * scale, *SPEC.extent)
    targets = head.targets(scenes, egos)
    assert targets["labels"].shape == (2, 64 * scale, 64 * scale) and targets["labels"].dtype == torch.long
    for i, (s, e) in enumerate(zip(scenes, egos)):
        np.testing.assert_array_equal(targets["labels"][i].numpy(), labeller(s, e, label_spec))
    out = head(torch.randn(2, 16, 64, 64))
    assert out["logits"].shape == (2, head.num_classes, 64 * scale, 64 * scale)

    perfect = {
        "logits": torch.nn.functional.one_hot(targets["labels"], head.num_classes).permute(0, 3, 1, 2).float() * 10
    }
    preds = head.predict(perfect)
    assert preds[0].dtype == np.uint8 and preds[0].shape == (64 * scale, 64 * scale)
    acc = head.metric()
    assert isinstance(acc, SegmentationAccumulator)
    head.update_metric(acc, preds, scenes, egos)
    result = acc.compute()
    assert head.main_metric in result
    assert "iou/background" not in result
    present = [k for k, v in result.items() if not math.isnan(v)]
    assert present and all(result[k] == 1.0 for k in present)
    assert result[head.main_metric] == 1.0


def test_segmentation_loss_decreases(scenes):
    torch.manual_seed(0)
    head = build_head("static_seg", SPEC, label_scale=2, class_weights=(1.0, 1.0, 4.0))
    targets = head.targets(scenes, [0, 0])
    down = targets["labels"][:, ::2, ::2]
    feature = torch.nn.functional.one_hot(down, 16).permute(0, 3, 1, 2).float()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(30):
        loss, parts = head.loss(head(feature), targets)
        first = parts["loss"] if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["loss"] < first / 2


def test_segmentation_arguments_are_checked():
    with pytest.raises(ValueError):
        build_head("static_seg", SPEC, classes=("background", "road"))
    with pytest.raises(ValueError):
        DynamicSegmentationHead(SPEC, task="static")
    with pytest.raises(ValueError):
        build_head("static_seg", SPEC, label_scale=0)
    odd = build_head("dynamic_seg", SPEC, label_shape=(96, 96))
    assert odd(torch.randn(1, 16, 64, 64))["logits"].shape == (1, 2, 96, 96)


@pytest.mark.parametrize("task", sorted(HEADS))
def test_heads_deterministic_and_differentiable(task):
    x = torch.randn(2, 16, 64, 64, requires_grad=True)
    torch.manual_seed(0)
    a = build_head(task, SPEC)
    torch.manual_seed(0)
    b = build_head(task, SPEC)
    out_a, out_b = a(x), b(x)
    for k in out_a:
        assert torch.equal(out_a[k], out_b[k])
    sum(v.float().mean() for v in out_a.values()).backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
