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

__all__ = ["warp_features", "warp_to_ego", "warp_batch_to_egos", "resize_features"]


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


def warp_to_ego(
    features: torch.Tensor, poses, ego_index: int, src: FeatureSpec, dst: FeatureSpec | None = None
) -> torch.Tensor:
    """Warp every agent's (N, C, H, W) map into agent ``ego_index``'s frame.

    ``poses`` is a sequence of N OPV2V poses (possibly noisy). The ego's own map
    goes through the same path, which is the identity when src == dst.
    """
    dst = dst or src
    thetas = np.stack([bev_affine_theta(relative_transform(p, poses[ego_index]), src, dst) for p in poses])
    return warp_features(features, thetas, (dst.height, dst.width))


def warp_batch_to_egos(
    features: torch.Tensor, poses, record_len, src: FeatureSpec, dst: FeatureSpec | None = None
) -> torch.Tensor:
    """Warp a batch of scenes: every agent's map into its own scene's ego frame.

    ``features`` (A, C, H, W) and ``poses`` (A, 6) hold the agents scene after
    scene; ``record_len[b]`` agents belong to scene b, the first being its ego.
    Returns (A, C, H_dst, W_dst); the egos' own maps pass through unchanged
    when src == dst.
    """
    dst = dst or src
    poses = np.asarray(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
    counts = [int(n) for n in (record_len.tolist() if isinstance(record_len, torch.Tensor) else record_len)]
    if sum(counts) != features.shape[0] or len(poses) != features.shape[0]:
        raise ValueError(
            f"record_len sums to {sum(counts)} but there are {features.shape[0]} feature maps and {len(poses)} poses"
        )
    thetas = []
    start = 0
    for n in counts:
        ego = poses[start]
        thetas.extend(bev_affine_theta(relative_transform(p, ego), src, dst) for p in poses[start : start + n])
        start += n
    return warp_features(features, np.stack(thetas), (dst.height, dst.width))


def resize_features(features: torch.Tensor, src: FeatureSpec, dst: FeatureSpec) -> torch.Tensor:
    """Resize (A, C, H, W) maps of ``src`` to ``dst`` over channels and space (trilinear).

    This is the "identity adapter" of collaboration without alignment: raw
    features are only interpolated onto the other grid and channel count, so
    their meaning is left as it was. The extents must match (see
    :meth:`FeatureSpec.check_resizable_to`).
    """
    src.check_resizable_to(dst)
    if features.shape[1:] != torch.Size(src.shape):
        raise ValueError(f"features have shape {tuple(features.shape[1:])}, the FeatureSpec says {src.shape}")
    if src.shape == dst.shape:
        return features
    out = F.interpolate(features.unsqueeze(1), size=dst.shape, mode="trilinear", align_corners=False)
    return out.squeeze(1)
