"""Warping BEV feature maps between agent frames (torch).

Bilinear ``grid_sample`` with zero padding and align_corners=False, as the
field does; the 2x3 theta comes from :func:`stamp_deploy.geometry.pose.bev_affine_theta`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..spec import FeatureSpec
from .pose import bev_affine_theta, relative_transform

__all__ = ["warp_features", "warp_to_ego"]


def warp_features(features: torch.Tensor, theta: torch.Tensor | np.ndarray, out_hw: tuple[int, int]) -> torch.Tensor:
    """Warp (N, C, H, W) features with (N, 2, 3) thetas onto an (H_out, W_out) grid."""
    if features.dim() != 4:
        raise ValueError(f"features must be (N, C, H, W), got {tuple(features.shape)}")
    theta = torch.as_tensor(theta, dtype=features.dtype, device=features.device)
    if theta.dim() == 2:
        theta = theta.unsqueeze(0).expand(features.shape[0], 2, 3)
    n, c = features.shape[:2]
    grid = F.affine_grid(theta, [n, c, out_hw[0], out_hw[1]], align_corners=False)
    return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def warp_to_ego(features: torch.Tensor, poses, ego_index: int, src: FeatureSpec, dst: FeatureSpec | None = None) -> torch.Tensor:
    """Warp every agent's (N, C, H, W) map into agent ``ego_index``'s frame.

    ``poses`` is a sequence of N OPV2V poses (possibly noisy). The ego's own map
    goes through the same path, which is the identity when src == dst.
    """
    dst = dst or src
    thetas = np.stack([bev_affine_theta(relative_transform(p, poses[ego_index]), src, dst) for p in poses])
    return warp_features(features, thetas, (dst.height, dst.width))
