"""Centre-based BEV vehicle detection head (CenterPoint-style, one class).

Outputs, at the head's grid (the fused feature's grid divided by ``stride``):

* ``"heatmap"`` ``(B, 1, Ho, Wo)``: logits of an object centre in the cell;
* ``"reg"`` ``(B, 8, Ho, Wo)``: box regression of the object the cell belongs
  to, channels :data:`REG_CHANNELS` = ``dx, dy`` (centre minus cell centre, in
  cells, along x/rows and y/columns), ``z`` (metres minus ``z_ref``),
  ``log_l, log_w, log_h`` (log of size over the anchor size), ``sin, cos`` of
  ``2*pi/yaw_period * yaw``.

Targets: a 2D Gaussian per object, elongated along its heading
(``sigma = gaussian_scale * size``, at least ``min_sigma`` cells), equal to 1
exactly at the cell holding the centre; regression is supervised at the cells
whose centre lies inside the object's footprint (and at the centre cell),
weighted by the Gaussian. Loss: CenterNet's penalty-reduced focal loss on the
heatmap plus ``reg_weight`` times smooth-L1 regression.

Decoding: sigmoid, 3x3 local maxima above ``score_threshold``, ``top_k`` by
score, rotated BEV NMS (``nms_iou``), at most ``max_detections`` boxes.

With the default ``yaw_period = pi`` the heading is predicted modulo 180
degrees (a box and its reverse have the same footprint, so BEV IoU and AP are
unaffected, and the front/back ambiguity of the sensor data is avoided);
decoded yaws lie in ``(-pi/2, pi/2]``. Use ``yaw_period = 2*pi`` for the full
heading.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...geometry.boxes import rotated_nms
from ...metrics import DetectionAccumulator
from ...spec import FeatureSpec
from ...world.labels import visible_boxes
from ..layers import conv_bn_relu
from .common import check_fused, scaled_spec

__all__ = ["REG_CHANNELS", "DetectionHead"]

REG_CHANNELS = ("dx", "dy", "z", "log_l", "log_w", "log_h", "sin", "cos")


class DetectionHead(nn.Module):
    """Centre-heatmap vehicle detector over a fused BEV feature of ``spec``.

    Parameters
    ----------
    spec:
        FeatureSpec of the fused feature (C, H, W and the metric extent).
    stride:
        Output stride relative to the fused feature (1 or 2; H, W divisible by it).
    hidden, branch_channels:
        Channels of the shared 3x3 conv and of each branch's 3x3 conv.
    anchor_size:
        Reference (l, w, h) in metres; sizes are regressed as log ratios to it.
    z_ref:
        Reference box-centre height in the agent frame (sensor-relative, metres).
    yaw_period:
        ``pi`` (default, heading modulo 180 degrees) or ``2*pi``.
    score_threshold, top_k, nms_iou, max_detections:
        Decoding.
    reg_weight, smooth_l1_beta, gaussian_scale, min_sigma:
        Targets and loss.
    iou_thresholds:
        Of the :class:`DetectionAccumulator` returned by :meth:`metric`.
    """

    task = "detection"
    main_metric = "ap@0.5"

    def __init__(
        self,
        spec: FeatureSpec,
        stride: int = 1,
        hidden: int = 32,
        branch_channels: int = 32,
        anchor_size: Sequence[float] = (4.5, 1.9, 1.6),
        z_ref: float = -1.0,
        yaw_period: float = math.pi,
        score_threshold: float = 0.1,
        top_k: int = 100,
        nms_iou: float = 0.15,
        max_detections: int = 100,
        reg_weight: float = 1.0,
        smooth_l1_beta: float = 1.0 / 9.0,
        gaussian_scale: float = 0.25,
        min_sigma: float = 0.5,
        iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7),
    ):
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride!r}")
        if spec.height % stride or spec.width % stride:
            raise ValueError(f"feature grid {spec.height}x{spec.width} is not divisible by stride {stride}")
        if not (math.isclose(yaw_period, math.pi) or math.isclose(yaw_period, 2 * math.pi)):
            raise ValueError(f"yaw_period must be pi or 2*pi, got {yaw_period!r}")
        if len(anchor_size) != 3 or min(anchor_size) <= 0:
            raise ValueError(f"anchor_size must be three positive lengths (l, w, h), got {anchor_size!r}")
        self.spec = spec
        self.stride = int(stride)
        self.out_spec = scaled_spec(spec, spec.height // stride, spec.width // stride)
        self.anchor_size = tuple(float(a) for a in anchor_size)
        self.z_ref = float(z_ref)
        self.yaw_period = float(yaw_period)
        self.yaw_factor = 2 * math.pi / self.yaw_period
        self.score_threshold = float(score_threshold)
        self.top_k = int(top_k)
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)
        self.reg_weight = float(reg_weight)
        self.smooth_l1_beta = float(smooth_l1_beta)
        self.gaussian_scale = float(gaussian_scale)
        self.min_sigma = float(min_sigma)
        self.iou_thresholds = tuple(iou_thresholds)

        self.shared = conv_bn_relu(spec.channels, hidden, stride=self.stride)
        self.heat_branch = nn.Sequential(conv_bn_relu(hidden, branch_channels), nn.Conv2d(branch_channels, 1, 1))
        self.reg_branch = nn.Sequential(
            conv_bn_relu(hidden, branch_channels), nn.Conv2d(branch_channels, len(REG_CHANNELS), 1)
        )
        nn.init.constant_(self.heat_branch[-1].bias, -math.log((1 - 0.1) / 0.1))  # prior 0.1
        nn.init.normal_(self.reg_branch[-1].weight, std=1e-3)
        nn.init.zeros_(self.reg_branch[-1].bias)

    # ------------------------------------------------------------------ forward
    def forward(self, fused: torch.Tensor) -> dict[str, torch.Tensor]:
        check_fused(fused, self.spec)
        f = self.shared(fused)
        return {"heatmap": self.heat_branch(f), "reg": self.reg_branch(f)}

    # ------------------------------------------------------------------ targets
    def gt_boxes(self, scene, ego_index: int, agent_indices=None) -> np.ndarray:
        """Detection ground truth of one scene in the ego frame (``visible_boxes``)."""
        return visible_boxes(scene, ego_index, self.spec, agent_indices=agent_indices)[0]

    def targets(self, scenes, ego_indices, agent_indices=None) -> dict[str, torch.Tensor]:
        """Targets of each (scene, ego) at the head's grid.

        ``agent_indices``: optional per-scene sequence of the collaborating
        agents whose visibility defines the ground truth (default: all).
        """
        if len(scenes) != len(ego_indices):
            raise ValueError(f"{len(scenes)} scenes but {len(ego_indices)} ego indices")
        agents = agent_indices if agent_indices is not None else [None] * len(scenes)
        return self.encode_boxes([self.gt_boxes(s, e, a) for s, e, a in zip(scenes, ego_indices, agents)])

    def encode_boxes(self, boxes_per_scene) -> dict[str, torch.Tensor]:
        """Targets from ``(M, 7)`` ego-frame boxes per scene.

        Returns ``heatmap`` ``(B, 1, Ho, Wo)`` in [0, 1] (1 at centres), ``reg``
        ``(B, 8, Ho, Wo)`` and ``reg_weight`` ``(B, 1, Ho, Wo)``.
        """
        o = self.out_spec
        b = len(boxes_per_scene)
        heat = np.zeros((b, o.height, o.width), np.float32)
        reg = np.zeros((b, len(REG_CHANNELS), o.height, o.width), np.float32)
        weight = np.zeros((b, o.height, o.width), np.float32)
        for i, boxes in enumerate(boxes_per_scene):
            for box in np.asarray(boxes, dtype=np.float64).reshape(-1, 7):
                self._draw(box, heat[i], reg[i], weight[i])
        return {
            "heatmap": torch.from_numpy(heat[:, None]),
            "reg": torch.from_numpy(reg),
            "reg_weight": torch.from_numpy(weight[:, None]),
        }

    def _draw(self, box: np.ndarray, heat: np.ndarray, reg: np.ndarray, weight: np.ndarray) -> None:
        o = self.out_spec
        mx, my = o.metres_per_cell
        x, y, z, l, w, h, yaw = box
        r0 = int(np.clip(np.floor((x - o.x_min) / mx), 0, o.height - 1))
        c0 = int(np.clip(np.floor((y - o.y_min) / my), 0, o.width - 1))
        sig_l = max(self.gaussian_scale * l, self.min_sigma * min(mx, my))
        sig_w = max(self.gaussian_scale * w, self.min_sigma * min(mx, my))
        reach = 0.5 * math.hypot(l, w) + 3.0 * max(sig_l, sig_w)
        rr = math.ceil(reach / mx) + 1
        rc = math.ceil(reach / my) + 1
        r_lo, r_hi = max(r0 - rr, 0), min(r0 + rr + 1, o.height)
        c_lo, c_hi = max(c0 - rc, 0), min(c0 + rc + 1, o.width)
        xs = o.x_min + (np.arange(r_lo, r_hi) + 0.5) * mx
        ys = o.y_min + (np.arange(c_lo, c_hi) + 0.5) * my
        dx = xs[:, None] - x
        dy = ys[None, :] - y
        c, s = math.cos(yaw), math.sin(yaw)
        u = c * dx + s * dy
        v = -s * dx + c * dy
        g = np.exp(-(u**2 / (2 * sig_l**2) + v**2 / (2 * sig_w**2)))
        g = np.where(g >= 0.01, g, 0.0)
        centre = np.zeros_like(g, dtype=bool)
        centre[r0 - r_lo, c0 - c_lo] = True
        g = np.where(centre, 1.0, np.minimum(g, 0.999))
        heat_w = heat[r_lo:r_hi, c_lo:c_hi]
        np.maximum(heat_w, g.astype(np.float32), out=heat_w)

        inside = ((np.abs(u) <= l / 2) & (np.abs(v) <= w / 2)) | centre
        wgt = np.where(inside, np.maximum(g, 0.01), 0.0)
        take = wgt > weight[r_lo:r_hi, c_lo:c_hi]
        if not take.any():
            return
        al, aw, ah = self.anchor_size
        values = np.stack(
            [
                np.broadcast_to((x - xs)[:, None] / mx, g.shape),
                np.broadcast_to((y - ys)[None, :] / my, g.shape),
                np.full_like(g, z - self.z_ref),
                np.full_like(g, math.log(l / al)),
                np.full_like(g, math.log(w / aw)),
                np.full_like(g, math.log(h / ah)),
                np.full_like(g, math.sin(self.yaw_factor * yaw)),
                np.full_like(g, math.cos(self.yaw_factor * yaw)),
            ]
        ).astype(np.float32)
        reg_w = reg[:, r_lo:r_hi, c_lo:c_hi]
        reg_w[:, take] = values[:, take]
        weight[r_lo:r_hi, c_lo:c_hi][take] = wgt[take]

    # --------------------------------------------------------------------- loss
    def loss(self, output: dict, targets: dict) -> tuple[torch.Tensor, dict[str, float]]:
        logits = output["heatmap"]
        reg = output["reg"]
        t_heat = targets["heatmap"].to(logits.device, logits.dtype)
        t_reg = targets["reg"].to(reg.device, reg.dtype)
        t_w = targets["reg_weight"].to(reg.device, reg.dtype)
        if t_heat.shape != logits.shape or t_reg.shape != reg.shape:
            raise ValueError(
                f"targets do not match the output: heatmap {tuple(t_heat.shape)} vs {tuple(logits.shape)}, "
                f"reg {tuple(t_reg.shape)} vs {tuple(reg.shape)}"
            )
        heat_loss = centre_focal_loss(logits, t_heat)
        per = F.smooth_l1_loss(reg, t_reg, reduction="none", beta=self.smooth_l1_beta).sum(dim=1, keepdim=True)
        reg_loss = (per * t_w).sum() / t_w.sum().clamp(min=1.0)
        total = heat_loss + self.reg_weight * reg_loss
        return total, {
            "loss": float(total.detach()),
            "heatmap": float(heat_loss.detach()),
            "reg": float(reg_loss.detach()),
        }

    # ------------------------------------------------------------------ predict
    @torch.no_grad()
    def predict(self, output: dict) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per scene ``(boxes (M, 7) float64, scores (M,) float64)`` in the ego frame, by descending score."""
        heat = torch.sigmoid(output["heatmap"].detach().float().cpu())
        reg = output["reg"].detach().float().cpu()
        peaks = heat == F.max_pool2d(heat, 3, stride=1, padding=1)
        o = self.out_spec
        mx, my = o.metres_per_cell
        al, aw, ah = self.anchor_size
        results = []
        for b in range(heat.shape[0]):
            score = heat[b, 0]
            cand = (peaks[b, 0] & (score >= self.score_threshold)).flatten().nonzero().flatten()
            if cand.numel() > self.top_k:
                cand = cand[torch.topk(score.flatten()[cand], self.top_k).indices]
            if cand.numel() == 0:
                results.append((np.zeros((0, 7)), np.zeros(0)))
                continue
            rows = torch.div(cand, o.width, rounding_mode="floor")
            cols = cand % o.width
            r = reg[b][:, rows, cols].double()  # (8, K)
            x = o.x_min + (rows.double() + 0.5 + r[0]) * mx
            y = o.y_min + (cols.double() + 0.5 + r[1]) * my
            z = r[2] + self.z_ref
            size = torch.exp(r[3:6].clamp(-4.0, 4.0)) * torch.tensor([al, aw, ah], dtype=torch.float64)[:, None]
            yaw = torch.atan2(r[6], r[7]) / self.yaw_factor
            boxes = torch.stack([x, y, z, size[0], size[1], size[2], yaw], dim=1).numpy()
            scores = score.flatten()[cand].double().numpy()
            keep = rotated_nms(boxes, scores, self.nms_iou, max_out=self.max_detections)
            results.append((boxes[keep], scores[keep]))
        return results

    # ------------------------------------------------------------------- metric
    def metric(self) -> DetectionAccumulator:
        return DetectionAccumulator(self.iou_thresholds)

    def update_metric(self, acc: DetectionAccumulator, predictions, scenes, ego_indices, agent_indices=None) -> None:
        if not (len(predictions) == len(scenes) == len(ego_indices)):
            raise ValueError(f"{len(predictions)} predictions, {len(scenes)} scenes, {len(ego_indices)} ego indices")
        agents = agent_indices if agent_indices is not None else [None] * len(scenes)
        for (boxes, scores), scene, ego, ag in zip(predictions, scenes, ego_indices, agents):
            acc.add(boxes, scores, self.gt_boxes(scene, ego, ag))


def centre_focal_loss(
    logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of centres (>= 1).

    ``target`` is the Gaussian heatmap (1 at centres); negatives near a centre
    are down-weighted by ``(1 - target) ** beta``.
    """
    pos = (target >= 1.0).to(logits.dtype)
    p = torch.sigmoid(logits)
    pos_term = (1 - p) ** alpha * F.logsigmoid(logits)
    neg_term = (1 - target) ** beta * p**alpha * F.logsigmoid(-logits)
    loss = -(pos * pos_term + (1 - pos) * neg_term).sum()
    return loss / pos.sum().clamp(min=1.0)
