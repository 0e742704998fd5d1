"""Per-location scaled dot-product attention across agents (V2VNet / OPV2V "AttFuse")."""

from __future__ import annotations

import math

import torch
from torch import nn

from .common import ego_indices, group_by_scene, masked_softmax, nonzero_mask

__all__ = ["AttentionFusion"]


class AttentionFusion(nn.Module):
    """Self-attention across the agents of a scene at every BEV location; the ego's row is kept.

    At location ``(h, w)`` the agents' feature vectors are the tokens. The ego's
    query attends to every agent's key (its own included),
    ``softmax(q_ego . k_a / sqrt(d))``, and the output is the weighted sum of
    the values. Without projection ``q = k = v = x`` (OPV2V's AttFuse, no
    parameters); with ``projection=True`` learned 1x1 convs give q, k (``d``
    channels) and v, and a 1x1 conv maps the result back to ``channels``.

    Agents whose feature is all-zero at a location (uncovered after warping,
    or dropped) are masked out of the softmax, so they do not change the ego's
    result; where no agent covers a location the output is 0.
    """

    def __init__(self, channels: int, projection: bool = False, key_channels: int | None = None):
        super().__init__()
        self.channels = int(channels)
        self.projection = bool(projection)
        d = int(key_channels or channels)
        self.key_channels = d if self.projection else self.channels
        if self.projection:
            self.query = nn.Conv2d(self.channels, d, 1)
            self.key = nn.Conv2d(self.channels, d, 1)
            self.value = nn.Conv2d(self.channels, self.channels, 1)
            self.out = nn.Conv2d(self.channels, self.channels, 1)
        self.last_weights: torch.Tensor | None = None  # (B, L, H, W) attention of each ego

    def forward(self, x: torch.Tensor, record_len) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.channels:
            raise ValueError(f"x must be (A, {self.channels}, H, W), got {tuple(x.shape)}")
        valid_a = nonzero_mask(x)  # (A, 1, H, W), from the raw (warped) features
        if self.projection:
            k_a, v_a = self.key(x), self.value(x)
        else:
            k_a = v_a = x
        keys, present = group_by_scene(k_a, record_len)  # (B, L, d, H, W)
        values, _ = group_by_scene(v_a, record_len)
        valid, _ = group_by_scene(valid_a, record_len)  # (B, L, 1, H, W)
        valid = valid[:, :, 0] & present[:, :, None, None]  # (B, L, H, W)

        ego = x[ego_indices(record_len, x.shape[0]).to(x.device)]
        q = self.query(ego) if self.projection else ego  # (B, d, H, W)
        scores = (q[:, None] * keys).sum(dim=2) / math.sqrt(self.key_channels)  # (B, L, H, W)
        weights = masked_softmax(scores, valid, dim=1)
        self.last_weights = weights.detach()
        fused = (weights[:, :, None] * values).sum(dim=1)  # (B, C, H, W)
        if self.projection:
            fused = self.out(fused) * valid.any(dim=1, keepdim=True).to(fused.dtype)
        return fused
