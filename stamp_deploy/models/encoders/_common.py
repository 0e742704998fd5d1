"""Pieces shared by the BEV encoders: input access, spec checks, grid indexing
and the small SECOND-FPN-like 2D backbone.

Every encoder reads only ``points``, ``images``, ``intrinsics``, ``extrinsics``
and ``record_len`` from the batch (a :class:`SceneBatch` or any object with
those attributes), so a user's own model can feed it the same inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from ...spec import FeatureSpec
from ..layers import conv_bn_relu

__all__ = ["BevBackbone", "BevEncoder", "agent_points", "check_spec", "grid_cells", "num_agents"]


def check_spec(spec: Any, encoder: str, multiple: int) -> FeatureSpec:
    """Raise ValueError unless ``spec`` is a FeatureSpec whose grid suits the strides."""
    if not isinstance(spec, FeatureSpec):
        raise ValueError(f"{encoder}: spec must be a FeatureSpec, got {type(spec).__name__}")
    if spec.height % multiple or spec.width % multiple:
        raise ValueError(
            f"{encoder}: output grid {spec.height}x{spec.width} is incompatible with the backbone's strides; "
            f"height and width must be multiples of {multiple}"
        )
    return spec


def check_z_range(z_range: Sequence[float], encoder: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in z_range)
    except (TypeError, ValueError):
        raise ValueError(f"{encoder}: z_range must be two numbers (z_min, z_max), got {z_range!r}") from None
    if not hi > lo:
        raise ValueError(f"{encoder}: z_range must satisfy z_min < z_max, got {z_range!r}")
    return lo, hi


def check_widths(widths: Sequence[int], n: int, name: str, encoder: str) -> tuple[int, ...]:
    w = tuple(int(v) for v in widths)
    if len(w) != n or any(v <= 0 for v in w):
        raise ValueError(f"{encoder}: {name} must be {n} positive integers, got {widths!r}")
    return w


def num_agents(batch: Any) -> int:
    """Total agents in the batch (sum of ``record_len``)."""
    return int(torch.as_tensor(batch.record_len).sum())


def agent_points(batch: Any, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(agent index (P,) int64, point features (P, 4) float32 x, y, z, intensity)."""
    pts = torch.as_tensor(batch.points)
    if pts.ndim != 2 or pts.shape[1] < 5:
        raise ValueError(f"batch.points must be (P, 5) [agent, x, y, z, intensity], got {tuple(pts.shape)}")
    pts = pts.to(device=device, dtype=torch.float32)
    return pts[:, 0].long(), pts[:, 1:5]


def grid_cells(
    agent: torch.Tensor,
    xyz: torch.Tensor,
    num_agents: int,
    origin: tuple[float, float],
    cell: tuple[float, float],
    size: tuple[int, int],
    z_range: tuple[float, float],
    z_bins: int = 1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flattened cell index of each point on an (A, Z, X, Y) grid.

    Rows run along x from ``origin[0]``, columns along y from ``origin[1]`` (the
    FeatureSpec convention). Returns (flat index of the kept points, the keep
    mask over all points, integer coordinates (K, 3) z, row, col of the kept
    points). Points outside the extent, outside ``[z_min, z_max)`` or with an
    agent index outside ``[0, num_agents)`` are dropped.
    """
    nx, ny = size
    z0, z1 = z_range
    ix = torch.floor((xyz[:, 0] - origin[0]) / cell[0]).long()
    iy = torch.floor((xyz[:, 1] - origin[1]) / cell[1]).long()
    iz = torch.floor((xyz[:, 2] - z0) / ((z1 - z0) / z_bins)).long()
    keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < z_bins)
    keep &= (agent >= 0) & (agent < num_agents) & torch.isfinite(xyz).all(dim=1)
    ix, iy, iz, a = ix[keep], iy[keep], iz[keep], agent[keep]
    flat = ((a * z_bins + iz) * nx + ix) * ny + iy
    return flat, keep, torch.stack([iz, ix, iy], dim=1)


class BevEncoder(nn.Module):
    """Base of the encoders: ``forward(batch) -> (A, C, H, W)`` features of ``spec``."""

    modality: str = ""
    spec: FeatureSpec

    @property
    def feature_spec(self) -> FeatureSpec:
        """The FeatureSpec of the output (the agent-model interface's name for it)."""
        return self.spec


class BevBackbone(nn.Module):
    """A small SECOND-FPN-like 2D backbone.

    Block 1 (``widths[0]`` channels) brings the input to the output grid
    (``in_stride`` 1 or 2); block 2 (``widths[1]`` channels) halves it once
    more. Block 2 is upsampled back (transposed conv), concatenated with
    block 1 and fused by a 1x1 conv + BN + ReLU into ``cout`` channels.
    Output grid = input grid / ``in_stride``; the output grid must be even.
    """

    def __init__(self, cin: int, cout: int, widths: tuple[int, int], in_stride: int = 1):
        super().__init__()
        if in_stride not in (1, 2):
            raise ValueError(f"BevBackbone: in_stride must be 1 or 2, got {in_stride}")
        w0, w1 = widths
        self.block1 = nn.Sequential(conv_bn_relu(cin, w0, 3, in_stride), conv_bn_relu(w0, w0))
        self.block2 = nn.Sequential(conv_bn_relu(w0, w1, 3, 2), conv_bn_relu(w1, w1))
        self.up2 = nn.Sequential(
            nn.ConvTranspose2d(w1, w0, 2, stride=2, bias=False), nn.BatchNorm2d(w0), nn.ReLU(inplace=True)
        )
        self.fuse = conv_bn_relu(2 * w0, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.block1(x)
        x2 = self.up2(self.block2(x1))
        return self.fuse(torch.cat([x1, x2], dim=1))
