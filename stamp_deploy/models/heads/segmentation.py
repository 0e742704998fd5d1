"""BEV semantic segmentation heads: static (road, lane) and dynamic (vehicle).

A small conv decoder (two 3x3 conv blocks at the feature grid, then a learned
transposed-conv upsampling by an integer factor, or bilinear resizing for any
other ratio, and a 1x1 classifier) maps the fused feature to per-pixel class
logits on a *label grid* over the same metric extent: the feature grid times
``label_scale`` (or an explicit ``label_shape``), so labels may be finer than
the feature. Targets come from :func:`stamp_deploy.world.labels.bev_static`
(``task="static"``: 0 background, 1 road, 2 lane) or
:func:`~stamp_deploy.world.labels.bev_dynamic` (``task="dynamic"``: 0
background, 1 vehicle) at the label grid, in the ego frame. Loss: per-pixel
cross-entropy (optional class weights). Predictions are ``(H_l, W_l)`` uint8
class-id maps; the metric is per-class IoU by class id
(:class:`SegmentationAccumulator`), background excluded from ``miou``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...metrics import SegmentationAccumulator
from ...spec import FeatureSpec
from ...world.labels import DYNAMIC_CLASSES, STATIC_CLASSES, bev_dynamic, bev_static
from ..layers import conv_bn_relu
from .common import check_fused, scaled_spec

__all__ = ["BevSegmentationHead", "DynamicSegmentationHead", "StaticSegmentationHead"]

_DEFAULT_CLASSES = {"static": STATIC_CLASSES, "dynamic": DYNAMIC_CLASSES}


class BevSegmentationHead(nn.Module):
    """Per-pixel BEV classifier over a fused feature of ``spec``.

    Parameters
    ----------
    spec:
        FeatureSpec of the fused feature.
    classes:
        Class names by id, background first (default: ``STATIC_CLASSES`` =
        ``("background", "road", "lane")`` for ``task="static"``,
        ``DYNAMIC_CLASSES`` = ``("background", "vehicle")`` for ``"dynamic"``).
    task:
        ``"static"`` (labels from ``bev_static``) or ``"dynamic"`` (``bev_dynamic``).
    label_scale:
        Label grid = feature grid times this integer (ignored if ``label_shape``).
    label_shape:
        Explicit ``(H_l, W_l)`` of the label grid.
    hidden:
        Channels of the decoder's 3x3 convs.
    class_weights:
        Optional cross-entropy weight per class id.

    ``main_metric`` is ``"miou"`` (mean IoU of road and lane) for static and
    ``"iou/vehicle"`` for dynamic segmentation.
    """

    def __init__(
        self,
        spec: FeatureSpec,
        classes: Sequence[str] | None = None,
        task: str = "static",
        label_scale: int = 1,
        label_shape: tuple[int, int] | None = None,
        hidden: int = 32,
        class_weights: Sequence[float] | None = None,
    ):
        super().__init__()
        if task not in _DEFAULT_CLASSES:
            raise ValueError(f"task must be 'static' or 'dynamic', got {task!r}")
        classes = tuple(classes) if classes is not None else _DEFAULT_CLASSES[task]
        expected = len(_DEFAULT_CLASSES[task])
        if len(classes) != expected:
            raise ValueError(f"task {task!r} has {expected} class ids {_DEFAULT_CLASSES[task]}; got classes {classes}")
        if label_shape is None:
            if int(label_scale) != label_scale or label_scale < 1:
                raise ValueError(f"label_scale must be a positive integer, got {label_scale!r}")
            label_shape = (spec.height * int(label_scale), spec.width * int(label_scale))
        self.spec = spec
        self.task = f"{task}_seg"
        self.kind = task
        self.classes = classes
        self.num_classes = len(classes)
        self.label_spec = scaled_spec(spec, label_shape[0], label_shape[1], channels=self.num_classes)
        self.main_metric = "miou" if task == "static" else f"iou/{classes[1]}"
        if class_weights is not None:
            cw = torch.as_tensor(class_weights, dtype=torch.float32)
            if cw.shape != (self.num_classes,) or bool((cw < 0).any()):
                raise ValueError(
                    f"class_weights must be {self.num_classes} non-negative numbers, got {class_weights!r}"
                )
            self.register_buffer("class_weights", cw, persistent=False)
        else:
            self.class_weights = None

        self.stem = conv_bn_relu(spec.channels, hidden)
        self.refine = conv_bn_relu(hidden, hidden)
        hl, wl = self.label_shape
        if (hl, wl) == (spec.height, spec.width):
            self.upsample: nn.Module = nn.Identity()
        elif hl % spec.height == 0 and wl % spec.width == 0 and hl // spec.height == wl // spec.width:
            k = hl // spec.height  # learned upsampling by an integer factor
            self.upsample = nn.Sequential(
                nn.ConvTranspose2d(hidden, hidden, k, stride=k, bias=False),
                nn.BatchNorm2d(hidden),
                nn.ReLU(inplace=True),
            )
        else:
            self.upsample = nn.Upsample(size=(hl, wl), mode="bilinear", align_corners=False)
        self.classifier = nn.Conv2d(hidden, self.num_classes, 1)

    @property
    def label_shape(self) -> tuple[int, int]:
        return (self.label_spec.height, self.label_spec.width)

    # ------------------------------------------------------------------ forward
    def forward(self, fused: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"logits": (B, num_classes, H_l, W_l)}``."""
        check_fused(fused, self.spec)
        f = self.upsample(self.refine(self.stem(fused)))
        return {"logits": self.classifier(f)}

    # ------------------------------------------------------------------ targets
    def labels(self, scene, ego_index: int) -> np.ndarray:
        """``(H_l, W_l)`` uint8 class ids of one scene in the ego frame at the label grid."""
        if self.kind == "static":
            return bev_static(scene, ego_index, self.label_spec)
        return bev_dynamic(scene, ego_index, self.label_spec)

    def targets(self, scenes, ego_indices) -> dict[str, torch.Tensor]:
        """``{"labels": (B, H_l, W_l) int64}``."""
        if len(scenes) != len(ego_indices):
            raise ValueError(f"{len(scenes)} scenes but {len(ego_indices)} ego indices")
        maps = np.stack([self.labels(s, e) for s, e in zip(scenes, ego_indices)]).astype(np.int64)
        return {"labels": torch.from_numpy(maps)}

    # --------------------------------------------------------------------- loss
    def loss(self, output: dict, targets: dict) -> tuple[torch.Tensor, dict[str, float]]:
        logits = output["logits"]
        labels = targets["labels"].to(logits.device).long()
        if labels.shape != (logits.shape[0],) + tuple(logits.shape[2:]):
            raise ValueError(f"labels {tuple(labels.shape)} do not match logits {tuple(logits.shape)}")
        weight = None if self.class_weights is None else self.class_weights.to(logits.device, logits.dtype)
        ce = F.cross_entropy(logits, labels, weight=weight)
        return ce, {"loss": float(ce.detach()), "ce": float(ce.detach())}

    # ------------------------------------------------------------------ predict
    @torch.no_grad()
    def predict(self, output: dict) -> list[np.ndarray]:
        """Per scene ``(H_l, W_l)`` uint8 class-id map (argmax)."""
        ids = output["logits"].detach().argmax(dim=1).to(torch.uint8).cpu().numpy()
        return [m for m in ids]

    # ------------------------------------------------------------------- metric
    def metric(self) -> SegmentationAccumulator:
        """Fresh accumulator reporting ``iou/<class>`` for every non-background class and ``miou``."""
        return SegmentationAccumulator(self.num_classes, {i: n for i, n in enumerate(self.classes) if i > 0})

    def update_metric(self, acc: SegmentationAccumulator, predictions, scenes, ego_indices) -> None:
        if not (len(predictions) == len(scenes) == len(ego_indices)):
            raise ValueError(f"{len(predictions)} predictions, {len(scenes)} scenes, {len(ego_indices)} ego indices")
        for pred, scene, ego in zip(predictions, scenes, ego_indices):
            acc.add(np.asarray(pred), self.labels(scene, ego))


class StaticSegmentationHead(BevSegmentationHead):
    """Road / lane BEV segmentation (``task="static"``); main metric ``"miou"``."""

    def __init__(self, spec: FeatureSpec, **kw):
        kw.setdefault("task", "static")
        if kw["task"] != "static":
            raise ValueError("StaticSegmentationHead is task='static'")
        super().__init__(spec, **kw)


class DynamicSegmentationHead(BevSegmentationHead):
    """Vehicle BEV segmentation (``task="dynamic"``); main metric ``"iou/vehicle"``."""

    def __init__(self, spec: FeatureSpec, **kw):
        kw.setdefault("task", "dynamic")
        if kw["task"] != "dynamic":
            raise ValueError("DynamicSegmentationHead is task='dynamic'")
        super().__init__(spec, **kw)
