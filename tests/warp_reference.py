"""NumPy twin of ``affine_grid`` + ``grid_sample`` (bilinear, zero padding, ``align_corners=False``): a
reference for the engine's ``reverter_warp`` graph in the tests (the engine warps in onnxruntime).
"""

from __future__ import annotations

import numpy as np

__all__ = ["warp_features_np"]


def _base(n: int) -> np.ndarray:
    return (2.0 * np.arange(n) + 1.0) / n - 1.0  # cell centres in normalised units (align_corners=False)


def warp_features_np(features: np.ndarray, theta: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Warp (C, H, W) ``features`` with a 2x3 ``theta`` onto an ``out_hw`` grid; float32 out."""
    if features.ndim != 3:
        raise ValueError(f"features must be (C, H, W), got {features.shape}")
    c, h_in, w_in = features.shape
    h, w = out_hw
    theta = np.asarray(theta, dtype=np.float64).reshape(2, 3)
    u, v = np.meshgrid(_base(w), _base(h))  # (h, w): u along width, v along height
    gx = theta[0, 0] * u + theta[0, 1] * v + theta[0, 2]
    gy = theta[1, 0] * u + theta[1, 1] * v + theta[1, 2]
    ix = ((gx + 1.0) * w_in - 1.0) / 2.0
    iy = ((gy + 1.0) * h_in - 1.0) / 2.0
    x0, y0 = np.floor(ix).astype(np.int64), np.floor(iy).astype(np.int64)
    fx, fy = ix - x0, iy - y0
    src = np.ascontiguousarray(features, dtype=np.float32).reshape(c, -1)
    out = np.zeros((c, h * w), dtype=np.float32)
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xx, yy = x0 + dx, y0 + dy
        ok = ((xx >= 0) & (xx < w_in) & (yy >= 0) & (yy < h_in)).reshape(-1)
        if not ok.any():
            continue
        idx = (yy * w_in + xx).reshape(-1)[ok]
        out[:, ok] += src[:, idx] * wgt.reshape(-1)[ok].astype(np.float32)
    return out.reshape(c, h, w)
