"""Element-wise max fusion (no parameters)."""

from __future__ import annotations

import torch
from torch import nn

from .common import group_by_scene, nonzero_mask

__all__ = ["MaxFusion"]


class MaxFusion(nn.Module):
    """Per scene, the element-wise maximum over its agents.

    At each location only agents whose feature vector is not all-zero take
    part (a neighbour's uncovered area, or a dropped agent, is absent rather
    than a zero observation), so a scene whose neighbours are all-zero returns
    exactly the ego's feature. Where no agent covers a location the output is 0.

    ``channels`` is accepted (and ignored) for a uniform constructor signature.
    """

    def __init__(self, channels: int | None = None):
        super().__init__()
        self.channels = channels

    def forward(self, x: torch.Tensor, record_len) -> torch.Tensor:
        if x.dim() != 4:
            raise ValueError(f"x must be (A, C, H, W), got {tuple(x.shape)}")
        grouped, present = group_by_scene(x, record_len)  # (B, L, C, H, W)
        b, l, c, h, w = grouped.shape
        valid = nonzero_mask(grouped.reshape(b * l, c, h, w)).reshape(b, l, 1, h, w)
        valid = valid & present.reshape(b, l, 1, 1, 1)
        neg = torch.finfo(x.dtype).min
        out = grouped.masked_fill(~valid, neg).amax(dim=1)
        return torch.where(valid.any(dim=1), out, torch.zeros_like(out))
