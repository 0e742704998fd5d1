"""PointPillars LiDAR encoder (Lang et al., CVPR 2019), small and pure torch.

Points are grouped into vertical pillars on a grid ``pillar_factor`` times
finer than the output FeatureSpec. Each point is augmented with its offset to
the pillar's point mean and to the pillar centre, embedded by a shared
Linear + LayerNorm + ReLU, and max-pooled per pillar (``scatter_reduce``, no
loop over pillars and no cap on points per pillar). The pillar features form a
BEV pseudo-image that a small SECOND-FPN-like 2D backbone turns into the
output map, whose stride is chosen so it is exactly the spec's (H, W).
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
    agent_points,
    check_spec,
    check_widths,
    check_z_range,
    grid_cells,
    num_agents,
)

__all__ = ["PointPillarsEncoder"]

_NAME = "PointPillarsEncoder"
POINT_FEATURES = 9  # x, y, z, intensity, offsets to pillar mean (3), offsets to pillar centre (x, y)


class PointPillarsEncoder(BevEncoder):
    """LiDAR points -> (A, C, H, W) BEV features of ``spec``.

    Args:
        spec: target FeatureSpec (its extent is the pillar grid's extent).
        pillar_channels: width of the pillar feature net.
        backbone_channels: (block 1, block 2) widths of the 2D backbone.
        pillar_factor: pillar grid = ``pillar_factor`` x the output grid (1 or 2).
        z_range: points with z outside ``[z_min, z_max)`` (sensor frame) are dropped.
    """

    modality = "lidar"

    def __init__(
        self,
        spec: FeatureSpec,
        pillar_channels: int = 32,
        backbone_channels: Sequence[int] = (32, 64),
        pillar_factor: int = 2,
        z_range: Sequence[float] = (-3.0, 2.0),
    ):
        super().__init__()
        self.spec = check_spec(spec, _NAME, 2)
        if pillar_factor not in (1, 2):
            raise ValueError(f"{_NAME}: pillar_factor must be 1 or 2, got {pillar_factor!r}")
        if int(pillar_channels) <= 0:
            raise ValueError(f"{_NAME}: pillar_channels must be positive, got {pillar_channels!r}")
        self.z_range = check_z_range(z_range, _NAME)
        self.pillar_factor = int(pillar_factor)
        self.pillar_channels = int(pillar_channels)
        widths = check_widths(backbone_channels, 2, "backbone_channels", _NAME)
        self.grid_size = (spec.height * pillar_factor, spec.width * pillar_factor)
        mx, my = spec.metres_per_cell
        self.pillar_size = (mx / pillar_factor, my / pillar_factor)

        self.pfn = nn.Sequential(
            nn.Linear(POINT_FEATURES, self.pillar_channels, bias=False),
            nn.LayerNorm(self.pillar_channels),
            nn.ReLU(inplace=True),
        )
        self.backbone = BevBackbone(self.pillar_channels, spec.channels, widths, in_stride=self.pillar_factor)

    # -- pillarisation ------------------------------------------------------
    def _pillarise(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
        """(flat pillar index (K,), kept point features (K, 4), counts per cell, A)."""
        device = self.pfn[0].weight.device
        n = num_agents(batch)
        agent, feats = agent_points(batch, device)
        s = self.spec
        flat, keep, _ = grid_cells(
            agent, feats[:, :3], n, (s.x_min, s.y_min), self.pillar_size, self.grid_size, self.z_range
        )
        cells = n * self.grid_size[0] * self.grid_size[1]
        counts = torch.bincount(flat, minlength=cells)
        return flat, feats[keep], counts, n

    def pillar_counts(self, batch: Any) -> torch.Tensor:
        """(A, Hp, Wp) number of kept points in each pillar (rows x, columns y)."""
        _, _, counts, n = self._pillarise(batch)
        return counts.view(n, *self.grid_size)

    def pseudo_image(self, batch: Any) -> torch.Tensor:
        """(A, pillar_channels, Hp, Wp) scattered pillar features (zero where empty)."""
        flat, pts, counts, n = self._pillarise(batch)
        hp, wp = self.grid_size
        cells = n * hp * wp
        xyz = pts[:, :3]
        # pillar mean of the points (per cell sums, gathered back to the points)
        sums = torch.zeros(cells, 3, device=xyz.device, dtype=xyz.dtype).index_add_(0, flat, xyz)
        mean = sums[flat] / counts[flat].clamp(min=1).unsqueeze(1).to(xyz.dtype)
        # pillar centres of the points
        s, (px, py) = self.spec, self.pillar_size
        row = torch.div(flat, wp, rounding_mode="floor") % hp
        col = flat % wp
        cx = s.x_min + (row.to(xyz.dtype) + 0.5) * px
        cy = s.y_min + (col.to(xyz.dtype) + 0.5) * py
        # normalised inputs: absolute position to about [-1, 1], offsets in pillar units
        hx, hy = 0.5 * (s.x_max - s.x_min), 0.5 * (s.y_max - s.y_min)
        z0, z1 = self.z_range
        hz, mz = 0.5 * (z1 - z0), 0.5 * (z1 + z0)
        x = torch.stack(
            [
                (xyz[:, 0] - (s.x_min + hx)) / hx,
                (xyz[:, 1] - (s.y_min + hy)) / hy,
                (xyz[:, 2] - mz) / hz,
                pts[:, 3],
                (xyz[:, 0] - mean[:, 0]) / px,
                (xyz[:, 1] - mean[:, 1]) / py,
                (xyz[:, 2] - mean[:, 2]) / hz,
                (xyz[:, 0] - cx) / px,
                (xyz[:, 1] - cy) / py,
            ],
            dim=1,
        )
        point_feat = self.pfn(x)  # (K, C) >= 0
        # max over the points of each non-empty pillar, then scatter the pillars to the canvas
        pillars, inverse = torch.unique(flat, return_inverse=True)
        c = self.pillar_channels
        pooled = point_feat.new_zeros(len(pillars), c).scatter_reduce(
            0, inverse.unsqueeze(1).expand(-1, c), point_feat, reduce="amax", include_self=False
        )
        canvas = point_feat.new_zeros(n, c, hp * wp)
        agent = torch.div(pillars, hp * wp, rounding_mode="floor")
        channel = torch.arange(c, device=canvas.device)
        canvas = canvas.index_put(
            (agent.unsqueeze(1), channel.unsqueeze(0), (pillars % (hp * wp)).unsqueeze(1)), pooled
        )
        return canvas.view(n, c, hp, wp)

    def forward(self, batch: Any) -> torch.Tensor:
        return self.backbone(self.pseudo_image(batch))
