"""SECOND-style voxel LiDAR encoder (Yan et al., Sensors 2018), dense and small.

A different family from PointPillars: the points are voxelised in 3D (a few
height bins), each voxel carries the mean of its points (offsets to the voxel
centre in voxel units, intensity) plus its occupancy ``log1p(count)``; dense
3D convolutions (SECOND's sparse middle extractor, made dense because the grid
is small) downsample the ground plane to the output grid and squeeze the
height; the remaining height bins are folded into channels ("height
compression") and a small 2D backbone produces the BEV map.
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

__all__ = ["VoxelEncoder"]

_NAME = "VoxelEncoder"
VOXEL_FEATURES = 5  # mean dx, dy, dz (voxel units, about the centre), mean intensity, log1p(count)


def _conv3d(cin: int, cout: int, stride: tuple[int, int, int]) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)
    )


def _out(n: int, stride: int) -> int:
    return (n - 1) // stride + 1  # kernel 3, padding 1


class VoxelEncoder(BevEncoder):
    """LiDAR points -> (A, C, H, W) BEV features of ``spec``.

    Args:
        spec: target FeatureSpec (its extent is the voxel grid's extent).
        z_bins: number of height bins over ``z_range``.
        voxel_factor: voxel grid = ``voxel_factor`` x the output grid in x and y (1 or 2).
        conv3d_channels: widths of the two 3D conv stages (after the first and the last height squeeze).
        backbone_channels: (block 1, block 2) widths of the 2D backbone.
        z_range: points with z outside ``[z_min, z_max)`` (sensor frame) are dropped.
    """

    modality = "lidar"

    def __init__(
        self,
        spec: FeatureSpec,
        z_bins: int = 8,
        voxel_factor: int = 2,
        conv3d_channels: Sequence[int] = (16, 32),
        backbone_channels: Sequence[int] = (64, 128),
        z_range: Sequence[float] = (-3.0, 2.0),
    ):
        super().__init__()
        self.spec = check_spec(spec, _NAME, 2)
        if voxel_factor not in (1, 2):
            raise ValueError(f"{_NAME}: voxel_factor must be 1 or 2, got {voxel_factor!r}")
        if isinstance(z_bins, bool) or not isinstance(z_bins, int) or z_bins < 2:
            raise ValueError(f"{_NAME}: z_bins must be an integer >= 2, got {z_bins!r}")
        self.z_range = check_z_range(z_range, _NAME)
        self.z_bins = z_bins
        self.voxel_factor = int(voxel_factor)
        c3 = check_widths(conv3d_channels, 2, "conv3d_channels", _NAME)
        widths = check_widths(backbone_channels, 2, "backbone_channels", _NAME)
        self.grid_size = (spec.height * voxel_factor, spec.width * voxel_factor)
        mx, my = spec.metres_per_cell
        self.voxel_size = (mx / voxel_factor, my / voxel_factor, (self.z_range[1] - self.z_range[0]) / z_bins)

        f = self.voxel_factor
        self.middle = nn.Sequential(
            _conv3d(VOXEL_FEATURES, c3[0], (2, f, f)),  # to the output grid, halve the height
            _conv3d(c3[0], c3[0], (1, 1, 1)),
            _conv3d(c3[0], c3[1], (2, 1, 1)),  # squeeze the height again
        )
        self.bev_depth = _out(_out(z_bins, 2), 2)
        self.backbone = BevBackbone(c3[1] * self.bev_depth, spec.channels, widths, in_stride=1)

    # -- voxelisation ---------------------------------------------------------
    def _voxelise(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor, int]:
        """(dense voxel features (A*Z*X*Y, F), counts (A*Z*X*Y,), A)."""
        device = self.middle[0][0].weight.device
        n = num_agents(batch)
        agent, feats = agent_points(batch, device)
        s = self.spec
        flat, keep, ijk = grid_cells(
            agent, feats[:, :3], n, (s.x_min, s.y_min), self.voxel_size[:2], self.grid_size, self.z_range, self.z_bins
        )
        pts = feats[keep]
        vx, vy, vz = self.voxel_size
        centre = torch.stack(
            [
                s.x_min + (ijk[:, 1].to(pts.dtype) + 0.5) * vx,
                s.y_min + (ijk[:, 2].to(pts.dtype) + 0.5) * vy,
                self.z_range[0] + (ijk[:, 0].to(pts.dtype) + 0.5) * vz,
            ],
            dim=1,
        )
        rel = (pts[:, :3] - centre) / pts.new_tensor([vx, vy, vz])
        cells = n * self.z_bins * self.grid_size[0] * self.grid_size[1]
        counts = torch.bincount(flat, minlength=cells)
        sums = torch.zeros(cells, 4, device=pts.device, dtype=pts.dtype)
        sums.index_add_(0, flat, torch.cat([rel, pts[:, 3:4]], dim=1))
        cnt = counts.to(pts.dtype).unsqueeze(1)
        voxels = torch.cat([sums / cnt.clamp(min=1.0), torch.log1p(cnt)], dim=1)
        return voxels, counts, n

    def voxel_counts(self, batch: Any) -> torch.Tensor:
        """(A, Z, Xv, Yv) number of kept points per voxel (z bins from z_min up, rows x, columns y)."""
        _, counts, n = self._voxelise(batch)
        return counts.view(n, self.z_bins, *self.grid_size)

    def voxel_grid(self, batch: Any) -> torch.Tensor:
        """(A, 5, Z, Xv, Yv) dense voxel features (zero where empty)."""
        voxels, _, n = self._voxelise(batch)
        grid = voxels.view(n, self.z_bins, self.grid_size[0], self.grid_size[1], VOXEL_FEATURES)
        return grid.permute(0, 4, 1, 2, 3).contiguous()

    def forward(self, batch: Any) -> torch.Tensor:
        x = self.middle(self.voxel_grid(batch))  # (A, C3, Z', H, W)
        a, c, d, h, w = x.shape
        return self.backbone(x.reshape(a, c * d, h, w))
