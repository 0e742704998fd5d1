"""Task heads D: fused BEV feature -> task output, with targets, loss, decoding and metric.

Every head is built from the FeatureSpec of the fused feature and implements

* ``forward(fused (B, C, H, W)) -> dict[str, Tensor]``;
* ``targets(scenes, ego_indices) -> dict[str, Tensor]`` (labels in each ego's frame);
* ``loss(output, targets) -> (total, {name: float})``;
* ``predict(output) -> list`` (one prediction per scene);
* ``metric()`` (fresh accumulator), ``update_metric(acc, predictions, scenes, ego_indices)``
  and ``main_metric`` (the key of ``acc.compute()`` that ranks models).

Registry (``task`` -> class; main metric):

* ``"detection"`` — :class:`DetectionHead`, ``"ap@0.5"``;
* ``"static_seg"`` — :class:`StaticSegmentationHead` (road, lane), ``"miou"``;
* ``"dynamic_seg"`` — :class:`DynamicSegmentationHead` (vehicle), ``"iou/vehicle"``.
"""

from __future__ import annotations

from torch import nn

from ...spec import FeatureSpec
from .detection import REG_CHANNELS, DetectionHead, centre_focal_loss
from .segmentation import (
    BevSegmentationHead,
    DynamicSegmentationHead,
    StaticSegmentationHead,
)

__all__ = [
    "HEADS",
    "REG_CHANNELS",
    "BevSegmentationHead",
    "DetectionHead",
    "DynamicSegmentationHead",
    "StaticSegmentationHead",
    "build_head",
    "centre_focal_loss",
]

HEADS: dict[str, type[nn.Module]] = {
    "detection": DetectionHead,
    "static_seg": StaticSegmentationHead,
    "dynamic_seg": DynamicSegmentationHead,
}


def build_head(task: str, spec: FeatureSpec, **kw) -> nn.Module:
    """Instantiate the head registered for ``task`` over a fused feature of ``spec``."""
    try:
        cls = HEADS[task]
    except KeyError:
        raise ValueError(f"unknown head task {task!r}; choose one of {', '.join(sorted(HEADS))}") from None
    return cls(spec, **kw)
