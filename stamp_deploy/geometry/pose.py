"""Poses and rigid transforms with OPV2V conventions (numpy only).

A pose is ``[x, y, z, roll, yaw, pitch]`` in metres and degrees, giving the
sensor frame in the world frame. ``x_to_world(pose)`` is the 4x4 matrix that
maps homogeneous points from that frame to the world. The relative transform
from agent i to agent j is ``inv(T_j) @ T_i``: it maps points in i's frame to
j's frame.
"""

from __future__ import annotations

import numpy as np

from ..spec import FeatureSpec

__all__ = [
    "x_to_world",
    "relative_transform",
    "transform_points",
    "transform_boxes",
    "bev_affine_theta",
    "PoseNoise",
    "pose_distance",
]


def _as_pose(pose) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (6,):
        raise ValueError(f"a pose is [x, y, z, roll, yaw, pitch]; got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"pose has non-finite values: {p.tolist()}")
    return p


def x_to_world(pose) -> np.ndarray:
    """4x4 sensor->world matrix of an OPV2V pose [x, y, z, roll, yaw, pitch] (deg)."""
    x, y, z, roll, yaw, pitch = _as_pose(pose)
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    cy, sy = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    cp, sp = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    m[0, 0] = cp * cy
    m[0, 1] = cy * sp * sr - sy * cr
    m[0, 2] = -cy * sp * cr - sy * sr
    m[1, 0] = sy * cp
    m[1, 1] = sy * sp * sr + cy * cr
    m[1, 2] = -sy * sp * cr + cy * sr
    m[2, 0] = sp
    m[2, 1] = -cp * sr
    m[2, 2] = cp * cr
    return m


def relative_transform(pose_i, pose_j) -> np.ndarray:
    """4x4 matrix mapping points in agent i's frame to agent j's frame: inv(T_j) T_i."""
    return np.linalg.inv(x_to_world(pose_j)) @ x_to_world(pose_i)


def transform_points(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, >=3) points; extra columns are carried along."""
    pts = np.asarray(points)
    out = pts.copy()
    xyz = pts[:, :3].astype(np.float64)
    out[:, :3] = (xyz @ matrix[:3, :3].T + matrix[:3, 3]).astype(pts.dtype)
    return out


def transform_boxes(boxes: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Transform (N, 7) boxes [x, y, z, l, w, h, yaw(rad)] by a 4x4 matrix.

    The heading is carried as the direction of the box's x axis projected on
    the ground plane, so roll and pitch of the transform do not bias it.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = b.copy()
    out[:, :3] = b[:, :3] @ matrix[:3, :3].T + matrix[:3, 3]
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], axis=1)
    h = heading @ matrix[:3, :3].T
    out[:, 6] = np.arctan2(h[:, 1], h[:, 0])
    return out.astype(np.asarray(boxes).dtype if np.asarray(boxes).dtype.kind == "f" else np.float64)


def bev_affine_theta(matrix_src_to_dst: np.ndarray, src: FeatureSpec, dst: FeatureSpec) -> np.ndarray:
    """2x3 ``affine_grid`` matrix that warps a BEV map of ``src`` into ``dst``'s frame.

    ``matrix_src_to_dst`` maps points of the source agent's frame into the
    destination agent's frame (``relative_transform(src_pose, dst_pose)``).
    For every output cell (normalised grid units of ``dst``, align_corners=False)
    the theta gives where to sample in the input map (normalised units of
    ``src``). Grid u (last axis) runs along y (width), v along x (height).
    Only the planar part (x, y, yaw) of the transform is used.
    """
    dst_to_src = np.linalg.inv(matrix_src_to_dst)
    r = dst_to_src[:2, :2]
    t = dst_to_src[:2, 3]
    # normalised (u, v, 1) of dst -> metric (x, y, 1) in dst frame
    hx_d, hy_d = (dst.x_max - dst.x_min) / 2, (dst.y_max - dst.y_min) / 2
    cx_d, cy_d = (dst.x_max + dst.x_min) / 2, (dst.y_max + dst.y_min) / 2
    uv_to_xy = np.array([[0.0, hx_d, cx_d], [hy_d, 0.0, cy_d], [0.0, 0.0, 1.0]])
    rigid = np.eye(3)
    rigid[:2, :2] = r
    rigid[:2, 2] = t
    hx_s, hy_s = (src.x_max - src.x_min) / 2, (src.y_max - src.y_min) / 2
    cx_s, cy_s = (src.x_max + src.x_min) / 2, (src.y_max + src.y_min) / 2
    # metric (x, y, 1) in src frame -> normalised (u, v, 1) of src
    xy_to_uv = np.array([[0.0, 1.0 / hy_s, -cy_s / hy_s], [1.0 / hx_s, 0.0, -cx_s / hx_s], [0.0, 0.0, 1.0]])
    theta = xy_to_uv @ rigid @ uv_to_xy
    return theta[:2, :].astype(np.float32)


def pose_distance(pose_i, pose_j) -> float:
    """Planar distance (m) between two poses, for the communication range."""
    a, b = _as_pose(pose_i), _as_pose(pose_j)
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


class PoseNoise:
    """Seeded Gaussian localisation noise: x, y in metres and yaw in degrees.

    The draw depends only on (seed, frame key, agent id), so every agent of
    every frame gets its own reproducible error regardless of iteration order.
    Ground truth keeps the clean pose; only the pose used to warp shared
    features is perturbed.
    """

    def __init__(self, sigma_xy: float = 0.0, sigma_yaw: float | None = None, seed: int = 0):
        if sigma_xy < 0 or (sigma_yaw is not None and sigma_yaw < 0):
            raise ValueError("pose noise sigma must be >= 0")
        self.sigma_xy = float(sigma_xy)
        self.sigma_yaw = float(sigma_xy if sigma_yaw is None else sigma_yaw)
        self.seed = int(seed)

    @property
    def enabled(self) -> bool:
        return self.sigma_xy > 0 or self.sigma_yaw > 0

    def apply(self, pose, frame_key: int, agent_id: int) -> np.ndarray:
        p = _as_pose(pose).copy()
        if not self.enabled:
            return p
        rng = np.random.default_rng([self.seed, int(frame_key) & 0xFFFFFFFF, int(agent_id) & 0xFFFFFFFF])
        d = rng.normal(size=3)
        p[0] += self.sigma_xy * d[0]
        p[1] += self.sigma_xy * d[1]
        p[4] += self.sigma_yaw * d[2]
        return p

    def __repr__(self) -> str:
        return f"PoseNoise(sigma_xy={self.sigma_xy}, sigma_yaw={self.sigma_yaw}, seed={self.seed})"
