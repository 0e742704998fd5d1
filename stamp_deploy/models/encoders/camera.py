"""Lift-Splat-Shoot camera encoder (Philion & Fidler, ECCV 2020), small.

Lift: a small CNN shared by all cameras predicts, at ``image_stride`` of the
image, a categorical depth distribution over ``depth_bins`` depths and a
context vector; their outer product gives features at every frustum point.
The network also sees each pixel's viewing ray in the agent frame (three extra
channels from K and the extrinsic), which makes the depth net camera-aware
(ground depth follows from ray elevation and mount height) at no parameter
cost. Splat: frustum points are placed in the agent frame from each sample's
own intrinsics and camera->LiDAR extrinsics and sum-pooled into the
FeatureSpec's BEV grid (``index_add_`` over flattened cell indices; points out
of the extent or z range are dropped). A small 2D BEV CNN maps the splatted
context to the spec's channels.

Pixel convention: pixel (row i, column j) covers ``[j, j+1) x [i, i+1)`` in
continuous image coordinates (the simulator's, with the principal point at
``(W/2, H/2)``). The image net downsamples only with kernel-4/stride-2/pad-1
convs, which map continuous coordinates exactly by 2, so feature cell (i, j)
at stride s is centred on pixel coordinates ``(s (j + 0.5), s (i + 0.5))``
whatever the image size.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from ...spec import FeatureSpec
from ._common import (
    BevBackbone,
    BevEncoder,
    check_spec,
    check_widths,
    check_z_range,
    grid_cells,
    num_agents,
)

__all__ = ["LiftSplatEncoder", "pixels_to_agent"]

_NAME = "LiftSplatEncoder"
_MEAN, _STD = 0.5, 0.25


def pixels_to_agent(
    uv: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
) -> torch.Tensor:
    """Back-project pixels at given depths to the agent (LiDAR) frame.

    Args:
        uv: (..., P, 2) continuous pixel coordinates (u right, v down).
        depth: (..., P) depth along the optical axis (camera z), metres.
        intrinsics: (..., 3, 3) pinhole K; extrinsics: (..., 4, 4) camera(OpenCV) -> agent.
    Returns:
        (..., P, 3) points x, y, z in the agent frame.
    """
    ones = torch.ones_like(uv[..., :1])
    pix = torch.cat([uv, ones], dim=-1) * depth.unsqueeze(-1)  # (..., P, 3) = d * [u, v, 1]
    cam = pix @ torch.linalg.inv(intrinsics).transpose(-1, -2)
    rot, trans = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    return cam @ rot.transpose(-1, -2) + trans.unsqueeze(-2)


def _down(cin: int, cout: int) -> nn.Sequential:
    # kernel 4, stride 2, padding 1: output (o + 0.5) is centred on input 2 (o + 0.5)
    return nn.Sequential(nn.Conv2d(cin, cout, 4, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class LiftSplatEncoder(BevEncoder):
    """Four (any number of) camera images -> (A, C, H, W) BEV features of ``spec``.

    Args:
        spec: target FeatureSpec; the splat grid is its grid.
        depth_range: (d_min, d_max) metres along the optical axis.
        depth_bins: number of depth bins (centres of equal bins over ``depth_range``).
        context_channels: width of the lifted context features.
        image_channels: widths of the image net's three stages.
        bev_channels: (block 1, block 2) widths of the BEV backbone.
        image_stride: 4 or 8, the image feature stride.
        z_range: frustum points with z outside ``[z_min, z_max)`` (agent frame) are dropped.
    """

    modality = "camera"

    def __init__(
        self,
        spec: FeatureSpec,
        depth_range: Sequence[float] = (1.0, 40.0),
        depth_bins: int = 32,
        context_channels: int = 32,
        image_channels: Sequence[int] = (16, 32, 64),
        bev_channels: Sequence[int] = (32, 64),
        image_stride: int = 8,
        z_range: Sequence[float] = (-5.0, 3.0),
    ):
        super().__init__()
        self.spec = check_spec(spec, _NAME, 2)
        try:
            d0, d1 = (float(v) for v in depth_range)
        except (TypeError, ValueError):
            raise ValueError(f"{_NAME}: depth_range must be two numbers (d_min, d_max), got {depth_range!r}") from None
        if not 0.0 < d0 < d1:
            raise ValueError(f"{_NAME}: depth_range must satisfy 0 < d_min < d_max, got {depth_range!r}")
        if isinstance(depth_bins, bool) or not isinstance(depth_bins, int) or depth_bins < 2:
            raise ValueError(f"{_NAME}: depth_bins must be an integer >= 2, got {depth_bins!r}")
        if image_stride not in (4, 8):
            raise ValueError(f"{_NAME}: image_stride must be 4 or 8, got {image_stride!r}")
        if int(context_channels) <= 0:
            raise ValueError(f"{_NAME}: context_channels must be positive, got {context_channels!r}")
        self.z_range = check_z_range(z_range, _NAME)
        self.depth_range = (d0, d1)
        self.depth_bins = depth_bins
        self.context_channels = int(context_channels)
        self.image_stride = int(image_stride)
        c = check_widths(image_channels, 3, "image_channels", _NAME)
        widths = check_widths(bev_channels, 2, "bev_channels", _NAME)
        step = (d1 - d0) / depth_bins
        self.register_buffer(
            "depths", d0 + step * (torch.arange(depth_bins, dtype=torch.float32) + 0.5), persistent=False
        )

        third = _down(c[1], c[2]) if image_stride == 8 else _conv(c[1], c[2])
        self.image_net = nn.Sequential(_down(3, c[0]), _down(c[0], c[1]), third, _conv(c[2], c[2]))
        self.head = nn.Sequential(
            _conv(c[2] + 3, c[2]),  # + the viewing ray (agent frame)
            nn.Conv2d(c[2], depth_bins + self.context_channels, 1),
        )
        self.bev = BevBackbone(self.context_channels, spec.channels, widths, in_stride=1)

    # -- geometry -------------------------------------------------------------
    def feature_pixels(self, h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
        """(h, w, 2) image coordinates (u, v) of the feature cells' centres."""
        s = float(self.image_stride)
        v = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * s
        u = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * s
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return torch.stack([uu, vv], dim=-1)

    def frustum_points(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """(A, N, D, h, w, 3) agent-frame points of every feature cell at every depth bin."""
        k = torch.as_tensor(intrinsics).to(self.depths.device, torch.float32)
        e = torch.as_tensor(extrinsics).to(self.depths.device, torch.float32)
        a, n = k.shape[:2]
        uv = self.feature_pixels(h, w, self.depths.device).reshape(1, 1, 1, h * w, 2)
        uv = uv.expand(a, n, self.depth_bins, h * w, 2).reshape(a, n, self.depth_bins * h * w, 2)
        d = self.depths.view(1, 1, -1, 1).expand(a, n, self.depth_bins, h * w).reshape(a, n, -1)
        return pixels_to_agent(uv, d, k, e).view(a, n, self.depth_bins, h, w, 3)

    @staticmethod
    def _rays(points: torch.Tensor) -> torch.Tensor:
        """(A*N, 3, h, w) unit viewing rays of the feature cells (agent frame), from the frustum points."""
        r = points[:, :, -1] - points[:, :, 0]
        r = r / r.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        return r.flatten(0, 1).permute(0, 3, 1, 2)

    # -- lift / splat -----------------------------------------------------------
    def lift(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(depth probabilities (A, N, D, h, w), context (A, N, C, h, w), frustum points (A, N, D, h, w, 3))."""
        device = self.depths.device
        images = torch.as_tensor(batch.images).to(device)
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ValueError(f"batch.images must be (A, N, H, W, 3), got {tuple(images.shape)}")
        a, n, hi, wi, _ = images.shape
        if hi < self.image_stride or wi < self.image_stride:
            raise ValueError(f"{_NAME}: images {hi}x{wi} are smaller than the image stride {self.image_stride}")
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float()
        if images.dtype == torch.uint8:
            x = x / 255.0
        x = (x - _MEAN) / _STD
        feat = self.image_net(x)
        h, w = feat.shape[-2:]
        points = self.frustum_points(batch.intrinsics, batch.extrinsics, h, w)
        if points.shape[:2] != (a, n):
            raise ValueError(f"{_NAME}: calibration for {tuple(points.shape[:2])} cameras, images for {(a, n)}")
        out = self.head(torch.cat([feat, self._rays(points)], dim=1))
        depth = out[:, : self.depth_bins].softmax(dim=1)
        ctx = out[:, self.depth_bins :]
        return depth.view(a, n, self.depth_bins, h, w), ctx.view(a, n, -1, h, w), points

    def bev_cells(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat BEV cell index (A*H*W grid) of frustum points (A, ..., 3): (index of kept, keep mask)."""
        a = points.shape[0]
        agent = torch.arange(a, device=points.device).view(a, *([1] * (points.ndim - 2))).expand(points.shape[:-1])
        s = self.spec
        flat, keep, _ = grid_cells(
            agent.reshape(-1),
            points.reshape(-1, 3),
            a,
            (s.x_min, s.y_min),
            s.metres_per_cell,
            (s.height, s.width),
            self.z_range,
        )
        return flat, keep

    def splat(self, depth: torch.Tensor, ctx: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Sum-pool the lifted features into (A, C, H, W)."""
        a = depth.shape[0]
        feats = depth.unsqueeze(3) * ctx.unsqueeze(2)  # (A, N, D, C, h, w)
        feats = feats.permute(0, 1, 2, 4, 5, 3).reshape(-1, self.context_channels)
        flat, keep = self.bev_cells(points)
        s = self.spec
        bev = torch.zeros(a * s.height * s.width, self.context_channels, device=feats.device, dtype=feats.dtype)
        bev = bev.index_add(0, flat, feats[keep])
        return bev.view(a, s.height, s.width, -1).permute(0, 3, 1, 2).contiguous()

    def forward(self, batch: Any) -> torch.Tensor:
        depth, ctx, points = self.lift(batch)
        if depth.shape[0] != num_agents(batch):
            raise ValueError(f"batch has {num_agents(batch)} agents but images for {depth.shape[0]}")
        return self.bev(self.splat(depth, ctx, points))
