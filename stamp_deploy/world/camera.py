"""Four pinhole RGB cameras rendered by per-pixel ray casting.

Cameras follow OPV2V's rig: front, right-rear, left-rear, back, mounted on the
roof. Images show the ground (asphalt, lane paint, verges), buildings and
vehicles with flat shading and distance haze. No depth is provided: a camera
model must lift to BEV on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import GROUND, NO_HIT, cast_rays, near_lane, on_road

__all__ = ["CameraConfig", "camera_rig", "render"]

# yaw (deg) of each camera in the vehicle frame (x forward, y left): front, right-rear, left-rear, back
RIG_YAW_DEG = (0.0, -110.0, 110.0, 180.0)
RIG_OFFSET = ((1.0, 0.0), (0.0, -0.7), (0.0, 0.7), (-1.5, 0.0))

_VEHICLE_PALETTE = np.array(
    [
        [200, 30, 30],
        [30, 60, 190],
        [230, 230, 235],
        [25, 25, 28],
        [150, 150, 155],
        [200, 170, 40],
        [40, 130, 60],
        [120, 40, 130],
    ],
    dtype=np.float64,
)
_BUILDING_PALETTE = np.array(
    [[150, 120, 100], [170, 160, 140], [120, 110, 115], [185, 150, 120], [140, 140, 150]], dtype=np.float64
)
_LIGHT = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])


@dataclass(frozen=True)
class CameraConfig:
    height: int = 72
    width: int = 128
    fov_deg: float = 100.0
    pitch_down_deg: float = 4.0
    max_range: float = 120.0
    mount_below_lidar: float = 0.35

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError("CameraConfig: images must be at least 8x8")
        if not 10.0 <= self.fov_deg <= 170.0:
            raise ValueError("CameraConfig: fov_deg must lie in [10, 170]")

    def intrinsic(self) -> np.ndarray:
        f = (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])


def camera_rig(cfg: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics (4, 3, 3), extrinsics (4, 4, 4) camera(OpenCV) -> LiDAR frame)."""
    k = np.repeat(cfg.intrinsic()[None], 4, axis=0)
    ext = np.zeros((4, 4, 4))
    p = np.radians(cfg.pitch_down_deg)
    for i, (yaw_deg, (ox, oy)) in enumerate(zip(RIG_YAW_DEG, RIG_OFFSET)):
        yaw = np.radians(yaw_deg)
        z = np.array([np.cos(p) * np.cos(yaw), np.cos(p) * np.sin(yaw), -np.sin(p)])
        x = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        y = np.cross(z, x)
        ext[i, :3, :3] = np.stack([x, y, z], axis=1)
        ext[i, :3, 3] = (ox, oy, -cfg.mount_below_lidar)
        ext[i, 3, 3] = 1.0
    return k, ext


def _pixel_rays(k: np.ndarray, h: int, w: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render(
    cfg: CameraConfig,
    lidar_to_world: np.ndarray,
    vehicles: np.ndarray,
    vehicle_ids: np.ndarray,
    ego_index: int,
    buildings: np.ndarray,
    roads: np.ndarray,
    lanes: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Render the 4 cameras: (4, H, W, 3) uint8."""
    k, ext = camera_rig(cfg)
    h, w = cfg.height, cfg.width
    rays_cam = _pixel_rays(k[0], h, w)
    n_veh = len(vehicles)
    others = np.ones(n_veh, dtype=bool)
    others[ego_index] = False  # the camera sits on the ego: its own body is not drawn
    boxes = np.concatenate([vehicles[others].reshape(-1, 7), buildings.reshape(-1, 7)], axis=0)
    colour_of_box = np.concatenate(
        [
            _VEHICLE_PALETTE[np.asarray(vehicle_ids)[others] % len(_VEHICLE_PALETTE)],
            _BUILDING_PALETTE[np.arange(len(buildings)) % len(_BUILDING_PALETTE)],
        ]
    ).reshape(-1, 3)
    images = np.zeros((4, h, w, 3), dtype=np.uint8)
    for i in range(4):
        cam_to_world = lidar_to_world @ ext[i]
        origin = cam_to_world[:3, 3]
        dirs = rays_cam @ cam_to_world[:3, :3].T
        res = cast_rays(origin, dirs, boxes, cfg.max_range)
        rgb = np.zeros((len(dirs), 3))
        # sky: brighter towards the horizon
        sky = res.hit == NO_HIT
        elev = np.clip(dirs[sky, 2], 0, 1)[:, None]
        rgb[sky] = (1 - elev) * np.array([205.0, 220.0, 235.0]) + elev * np.array([110.0, 150.0, 210.0])
        ground = res.hit == GROUND
        if ground.any():
            gxy = origin[:2] + dirs[ground, :2] * res.t[ground, None]
            road = on_road(gxy, roads)
            paint = near_lane(gxy, lanes) & road
            col = np.where(road[:, None], np.array([72.0, 72.0, 78.0]), np.array([95.0, 118.0, 78.0]))
            col[paint] = (235.0, 235.0, 225.0)
            rgb[ground] = col
        solid = res.hit >= 0
        if solid.any():
            shade = 0.45 + 0.55 * np.clip(res.normal[solid] @ _LIGHT, 0, 1)
            rgb[solid] = colour_of_box[res.hit[solid]] * shade[:, None]
        hit_any = ~sky
        haze = 1.0 - np.exp(-res.t[hit_any] / 140.0)
        rgb[hit_any] = rgb[hit_any] * (1 - haze[:, None]) + np.array([200.0, 212.0, 225.0]) * haze[:, None]
        rgb += rng.normal(0.0, 3.0, size=rgb.shape)
        images[i] = np.clip(rgb, 0, 255).reshape(h, w, 3).astype(np.uint8)
    return images
