"""Pyramid fusion in the spirit of HEAL (Lu et al., ICLR 2024).

Every agent's (warped) feature goes through a small multi-scale backbone
(levels at stride 1, 2, 4, ...). At each level a 1x1 conv predicts a
foreground/occupancy logit per agent and location; a softmax over the agents
of the scene (only over agents that cover the location) turns the logits into
fusion weights, and the level's features are weight-summed. The fused levels
are brought back to the input resolution, concatenated and mapped back to
``channels``.

The occupancy logits of the last forward are kept in ``last_occupancy`` (one
``(A, 1, h_l, w_l)`` tensor per level, with gradient) so the owner can add
HEAL's foreground supervision with :func:`occupancy_loss`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..layers import conv_bn_relu
from .common import (
    as_record_len,
    downsample_mask,
    group_by_scene,
    masked_softmax,
    nonzero_mask,
)

__all__ = ["PyramidFusion", "occupancy_loss"]


class _Residual(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.bn(self.conv(x)))


class PyramidFusion(nn.Module):
    """Multi-scale, occupancy-weighted fusion (HEAL-style).

    Parameters
    ----------
    channels:
        C of the input and of the output.
    level_channels:
        Channels of each pyramid level; level ``l`` has stride ``2**l``
        (default three levels: stride 1, 2, 4).
    level_blocks:
        3x3 conv blocks per level (the first of a level ``l > 0`` has stride 2;
        the extra ones are residual).
    up_channels:
        Channels of each level after upsampling back to stride 1 (default ``channels // 2``).
    stem_kernel:
        Kernel of level 0's first conv (3, or 1 for a cheaper pointwise stride-1 level).

    The input height and width must be divisible by ``2 ** (levels - 1)``.
    """

    def __init__(
        self,
        channels: int,
        level_channels: Sequence[int] = (16, 48, 96),
        level_blocks: Sequence[int] = (1, 1, 2),
        up_channels: int | None = None,
        stem_kernel: int = 3,
    ):
        super().__init__()
        if len(level_channels) != len(level_blocks) or not level_channels:
            raise ValueError("level_channels and level_blocks must be non-empty and of equal length")
        if any(n < 1 for n in level_blocks):
            raise ValueError(f"level_blocks must all be >= 1, got {tuple(level_blocks)}")
        self.channels = int(channels)
        self.level_channels = tuple(int(c) for c in level_channels)
        self.level_blocks = tuple(int(n) for n in level_blocks)
        self.up_channels = int(up_channels or max(channels // 2, 8))
        self.levels = nn.ModuleList()
        self.occupancy = nn.ModuleList()
        self.ups = nn.ModuleList()
        c_prev = self.channels
        for lvl, (c, n) in enumerate(zip(self.level_channels, self.level_blocks)):
            stride = 1 if lvl == 0 else 2
            kernel = int(stem_kernel) if lvl == 0 else 3
            blocks = [conv_bn_relu(c_prev, c, kernel=kernel, stride=stride)] + [_Residual(c) for _ in range(n - 1)]
            self.levels.append(nn.Sequential(*blocks))
            self.occupancy.append(nn.Conv2d(c, 1, 1))
            scale = 2**lvl
            if scale == 1:
                up = nn.Conv2d(c, self.up_channels, 1, bias=False)
            else:
                up = nn.ConvTranspose2d(c, self.up_channels, scale, stride=scale, bias=False)
            self.ups.append(nn.Sequential(up, nn.BatchNorm2d(self.up_channels), nn.ReLU(inplace=True)))
            c_prev = c
        self.out = nn.Sequential(
            nn.Conv2d(self.up_channels * len(self.level_channels), self.channels, 1, bias=False),
            nn.BatchNorm2d(self.channels),
            nn.ReLU(inplace=True),
        )
        self.last_occupancy: list[torch.Tensor] = []
        self.last_valid: list[torch.Tensor] = []
        self.last_weights: list[torch.Tensor] = []

    @property
    def num_levels(self) -> int:
        return len(self.level_channels)

    def forward(self, x: torch.Tensor, record_len) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.channels:
            raise ValueError(f"x must be (A, {self.channels}, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        div = 2 ** (self.num_levels - 1)
        if h % div or w % div:
            raise ValueError(f"PyramidFusion with {self.num_levels} levels needs H, W divisible by {div}; got {h}x{w}")
        rl = None if record_len is None else as_record_len(record_len, x.shape[0])
        valid0 = nonzero_mask(x)  # (A, 1, H, W)
        feat = x
        occupancies, valids, weights_all, ups = [], [], [], []
        for level, occ_head, up in zip(self.levels, self.occupancy, self.ups):
            feat = level(feat)  # per agent
            occ = occ_head(feat)  # (A, 1, h_l, w_l) logits
            valid = downsample_mask(valid0, tuple(feat.shape[-2:]))
            occ_g, present = group_by_scene(occ, rl)  # (B, L, 1, h, w)
            valid_g, _ = group_by_scene(valid, rl)
            valid_g = valid_g & present[:, :, None, None, None]
            wts = masked_softmax(occ_g, valid_g, dim=1)  # (B, L, 1, h, w)
            feat_g, _ = group_by_scene(feat, rl)
            fused = (wts * feat_g).sum(dim=1)  # (B, c_l, h, w)
            ups.append(up(fused))
            occupancies.append(occ)
            valids.append(valid)
            weights_all.append(wts.detach()[:, :, 0])
        self.last_occupancy = occupancies
        self.last_valid = valids
        self.last_weights = weights_all
        return self.out(torch.cat(ups, dim=1))


def occupancy_loss(
    logits,
    target_mask: torch.Tensor,
    valid=None,
    kind: str = "focal",
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> torch.Tensor:
    """Foreground supervision of the occupancy logits (HEAL).

    ``logits``: one ``(A, 1, h, w)`` tensor or a list of them (one per pyramid
    level, e.g. ``fusion.last_occupancy``); the loss is averaged over levels.
    ``target_mask``: ``(A, 1, H, W)`` or ``(A, H, W)`` foreground (bool/0-1) in
    each agent's *warped* frame at any resolution; it is resized to each level
    (a coarse cell is foreground if any fine cell is). ``valid``: optional mask
    of the same layout (or a list matching ``logits``, e.g. ``fusion.last_valid``)
    restricting the loss to covered cells. ``kind``: ``"focal"`` (sigmoid focal
    loss, normalised by the number of foreground cells) or ``"bce"`` (mean).
    """
    levels = list(logits) if isinstance(logits, (list, tuple)) else [logits]
    if not levels:
        raise ValueError("occupancy_loss needs at least one logits tensor")
    if kind not in ("focal", "bce"):
        raise ValueError(f"kind must be 'focal' or 'bce', got {kind!r}")
    target = torch.as_tensor(target_mask)
    if target.dim() == 3:
        target = target[:, None]
    target = target.to(levels[0].device) != 0
    if valid is not None and not isinstance(valid, (list, tuple)):
        v = torch.as_tensor(valid)
        valid = [v[:, None] if v.dim() == 3 else v] * len(levels)
    total = levels[0].new_zeros(())
    for i, lg in enumerate(levels):
        t = downsample_mask(target, tuple(lg.shape[-2:])).to(lg.dtype)
        m = None if valid is None else downsample_mask(valid[i].to(lg.device) != 0, tuple(lg.shape[-2:])).to(lg.dtype)
        ce = F.binary_cross_entropy_with_logits(lg, t, reduction="none")
        if kind == "bce":
            total = total + ((ce * m).sum() / m.sum().clamp(min=1.0) if m is not None else ce.mean())
            continue
        p = torch.sigmoid(lg)
        p_t = p * t + (1 - p) * (1 - t)
        a_t = alpha * t + (1 - alpha) * (1 - t)
        fl = a_t * (1 - p_t) ** gamma * ce
        if m is not None:
            fl = fl * m
        total = total + fl.sum() / (t if m is None else t * m).sum().clamp(min=1.0)
    return total / len(levels)
