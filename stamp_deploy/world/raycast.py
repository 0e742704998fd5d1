"""Ray casting against the ground plane and oriented boxes (numpy).

Both sensors use it: the LiDAR casts one ray per beam and azimuth, the
cameras one ray per pixel, so occlusion is exact for both. Also holds the
ground classification (road, lane marking) shared with the BEV labels.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RayHits", "cast_rays", "GROUND", "NO_HIT", "on_road", "near_lane", "LANE_HALF_WIDTH"]

GROUND = -1
NO_HIT = -2
LANE_HALF_WIDTH = 0.15  # painted lines are ~0.3 m wide


class RayHits:
    """Result of :func:`cast_rays` for N rays."""

    __slots__ = ("t", "hit", "normal")

    def __init__(self, t: np.ndarray, hit: np.ndarray, normal: np.ndarray):
        self.t = t  # (N,) distance along the (unit) ray; inf when nothing was hit
        self.hit = hit  # (N,) box index, GROUND or NO_HIT
        self.normal = normal  # (N, 3) world-frame surface normal at the hit


def _hit_ground(origin: np.ndarray, d: np.ndarray, t_best: np.ndarray, hit: np.ndarray, normal: np.ndarray) -> None:
    """Record the rays' hits of the ground plane z=0 where they are nearer than ``t_best``."""
    down = d[:, 2] < -1e-9
    t_ground = np.where(down, -origin[2] / np.where(down, d[:, 2], -1.0), np.inf)
    g = t_ground < t_best
    t_best[g] = t_ground[g]
    hit[g] = GROUND
    normal[g] = (0.0, 0.0, 1.0)


def _entry_normals(
    ok: np.ndarray,
    t_near: np.ndarray,
    nx: np.ndarray,
    ny: np.ndarray,
    lx: np.ndarray,
    ly: np.ndarray,
    dz: np.ndarray,
    c: float,
    s: float,
) -> np.ndarray:
    """World-frame normals of the faces the rays ``ok`` enter a box by: the axis whose slab was entered last."""
    tn = t_near[ok]
    on_x = nx[ok] == tn
    on_y = ~on_x & (ny[ok] == tn)
    on_z = ~on_x & ~on_y
    nl_x = np.where(on_x, -np.sign(lx[ok]), 0.0)
    nl_y = np.where(on_y, -np.sign(ly[ok]), 0.0)
    nl_z = np.where(on_z, -np.sign(dz[ok]), 0.0)
    return np.stack([c * nl_x - s * nl_y, s * nl_x + c * nl_y, nl_z], axis=1)


def _hit_box(
    k: int,
    b: np.ndarray,
    origin: np.ndarray,
    safe: np.ndarray,
    inv_z: np.ndarray,
    max_range: float,
    t_best: np.ndarray,
    hit: np.ndarray,
    normal: np.ndarray,
) -> None:
    """Record the rays' hits of box ``k`` (slab test in its yaw frame) where they are nearer than ``t_best``;
    a box whose bounding sphere lies beyond ``max_range`` is skipped."""
    dx, dy, dz = safe[:, 0], safe[:, 1], safe[:, 2]
    rel = origin - b[:3]
    radius = 0.5 * np.linalg.norm(b[3:6])
    if np.linalg.norm(rel) - radius > max_range:
        return
    c, s = np.cos(b[6]), np.sin(b[6])
    # rotate the ray into the box frame (yaw only); slab test per axis
    ox, oy, oz = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    lx = np.where(np.abs(lx) < 1e-12, 1e-12, lx)
    ly = np.where(np.abs(ly) < 1e-12, 1e-12, ly)
    hx, hy, hz = b[3] / 2, b[4] / 2, b[5] / 2
    inv_x, inv_y = 1.0 / lx, 1.0 / ly
    ax, bx = (-hx - ox) * inv_x, (hx - ox) * inv_x
    ay, by = (-hy - oy) * inv_y, (hy - oy) * inv_y
    az, bz = (-hz - oz) * inv_z, (hz - oz) * inv_z
    nx, ny, nz = np.minimum(ax, bx), np.minimum(ay, by), np.minimum(az, bz)
    t_near = np.maximum(np.maximum(nx, ny), nz)
    t_far = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
    ok = (t_far >= t_near) & (t_near > 1e-6) & (t_near < t_best)
    if not ok.any():
        return
    t_best[ok] = t_near[ok]
    hit[ok] = k
    normal[ok] = _entry_normals(ok, t_near, nx, ny, lx, ly, dz, c, s)


def cast_rays(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range: float) -> RayHits:
    """First intersection of rays ``origin + t * dirs`` (unit dirs) with z=0 and boxes.

    ``boxes`` is (B, 7) ``[x, y, z, l, w, h, yaw]`` (centre, full sizes).
    Boxes whose bounding sphere lies beyond ``max_range`` are skipped.
    """
    origin = np.asarray(origin, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    n = len(d)
    t_best = np.full(n, np.inf)
    hit = np.full(n, NO_HIT, dtype=np.int64)
    normal = np.zeros((n, 3))
    _hit_ground(origin, d, t_best, hit, normal)

    safe = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv_z = 1.0 / safe[:, 2]
    for k, b in enumerate(np.asarray(boxes, dtype=np.float64).reshape(-1, 7)):
        _hit_box(k, b, origin, safe, inv_z, max_range, t_best, hit, normal)

    far = t_best > max_range
    t_best[far] = np.inf
    hit[far] = NO_HIT
    return RayHits(t_best, hit, normal)


def on_road(xy: np.ndarray, roads: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside any drivable rectangle ``[cx, cy, length, width, yaw]``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(xy), dtype=bool)
    for cx, cy, length, width, yaw in np.asarray(roads).reshape(-1, 5):
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
        u = c * dx + s * dy
        v = -s * dx + c * dy
        out |= (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)
    return out


def near_lane(xy: np.ndarray, lanes: np.ndarray, half_width: float = LANE_HALF_WIDTH, chunk: int = 64) -> np.ndarray:
    """(N,) bool: points within ``half_width`` of any lane-marking segment."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(xy), dtype=bool)
    lanes = np.asarray(lanes, dtype=np.float64).reshape(-1, 4)
    if len(lanes) == 0 or len(xy) == 0:
        return out
    # keep only segments whose bounding box is near the points
    lo, hi = xy.min(axis=0) - half_width, xy.max(axis=0) + half_width
    seg_lo = np.minimum(lanes[:, :2], lanes[:, 2:])
    seg_hi = np.maximum(lanes[:, :2], lanes[:, 2:])
    lanes = lanes[np.all(seg_hi >= lo, axis=1) & np.all(seg_lo <= hi, axis=1)]
    for i in range(0, len(lanes), chunk):
        seg = lanes[i : i + chunk]
        a, b = seg[:, :2], seg[:, 2:]
        ab = b - a
        denom = np.maximum((ab**2).sum(axis=1), 1e-12)
        ap = xy[:, None, :] - a[None]
        t = np.clip((ap * ab[None]).sum(axis=2) / denom[None], 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        d2 = ((xy[:, None, :] - closest) ** 2).sum(axis=2)
        out |= (d2 <= half_width**2).any(axis=1)
    return out
