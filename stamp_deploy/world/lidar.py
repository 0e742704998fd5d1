"""Multi-beam spinning LiDAR by 3D ray casting.

Beams are spread over a vertical field of view and swept through 360 degrees.
Returns come from the ground, buildings and vehicles with exact occlusion;
the sensor's own vehicle body is masked, returns drop out more often with
range (so far objects get sparse), ranges carry Gaussian noise, and intensity
depends on the surface (paint is bright) and incidence angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import GROUND, NO_HIT, cast_rays, near_lane, on_road

__all__ = ["LidarConfig", "scan", "ego_body"]


@dataclass(frozen=True)
class LidarConfig:
    beams: int = 32
    elevation_min_deg: float = -25.0
    elevation_max_deg: float = 5.0
    azimuth_steps: int = 720  # 0.5 degree
    max_range: float = 50.0
    range_noise_m: float = 0.02
    dropout_near: float = 0.03  # drop probability at zero range
    dropout_far: float = 0.45  # drop probability at max range
    mount_height: float = 0.3  # above the vehicle roof

    def __post_init__(self) -> None:
        if self.beams < 1 or self.azimuth_steps < 8 or self.max_range <= 0:
            raise ValueError("LidarConfig: beams >= 1, azimuth_steps >= 8 and max_range > 0 required")
        if not self.elevation_min_deg < self.elevation_max_deg:
            raise ValueError("LidarConfig: elevation_min_deg must be below elevation_max_deg")

    def directions(self) -> np.ndarray:
        """(beams * azimuth_steps, 3) unit rays in the sensor frame."""
        el = np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.beams))
        az = np.linspace(-np.pi, np.pi, self.azimuth_steps, endpoint=False)
        el_g, az_g = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1).reshape(
            -1, 3
        )


def ego_body(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sensor vehicle's body as seen from its roof: a cabin and a lower hull.

    A full-size box under a roof-mounted sensor would hide the ground out to
    15 m; the two-box body gives the few-metre blind ring of real cars.
    """
    x, y, _z, l, w, h, yaw = box
    cabin = np.array([x, y, h / 2, 0.5 * l, 0.85 * w, h, yaw])
    lower = np.array([x, y, 0.3 * h, l, w, 0.6 * h, yaw])
    return cabin, lower


def scan(
    cfg: LidarConfig,
    sensor_to_world: np.ndarray,
    vehicles: np.ndarray,
    ego_index: int,
    buildings: np.ndarray,
    roads: np.ndarray,
    lanes: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One sweep. Returns (points (N, 4) float32 in the sensor frame, hits per vehicle (V,) int32)."""
    rot, origin = sensor_to_world[:3, :3], sensor_to_world[:3, 3]
    dirs = cfg.directions() @ rot.T
    n_veh = len(vehicles)
    cabin, lower = ego_body(vehicles[ego_index])
    vehicles = vehicles.reshape(-1, 7).copy()
    vehicles[ego_index] = cabin
    boxes = np.concatenate([vehicles, buildings.reshape(-1, 7), lower[None]], axis=0)
    res = cast_rays(origin, dirs, boxes, cfg.max_range)

    keep = res.hit != NO_HIT
    keep &= (res.hit != ego_index) & (res.hit != len(boxes) - 1)  # own body masked
    r = res.t
    p_drop = cfg.dropout_near + (cfg.dropout_far - cfg.dropout_near) * np.clip(r / cfg.max_range, 0, 1) ** 2
    keep &= rng.random(len(r)) >= np.where(np.isfinite(r), p_drop, 1.0)
    idx = np.nonzero(keep)[0]
    r_noisy = r[idx] + rng.normal(0.0, cfg.range_noise_m, size=len(idx))
    pts_world = origin + dirs[idx] * r_noisy[:, None]

    hit = res.hit[idx]
    cos_inc = np.abs((res.normal[idx] * dirs[idx]).sum(axis=1))
    reflect = np.full(len(idx), 0.25)
    ground = hit == GROUND
    if ground.any():
        gxy = pts_world[ground, :2]
        road = on_road(gxy, roads)
        paint = near_lane(gxy, lanes)
        reflect[ground] = np.where(paint, 0.75, np.where(road, 0.1, 0.3))  # paint > verge (grass) > asphalt
    is_vehicle = (hit >= 0) & (hit < n_veh)
    reflect[is_vehicle] = 0.45
    is_building = hit >= n_veh
    reflect[is_building] = 0.3
    intensity = reflect * (0.35 + 0.65 * cos_inc) * (1.0 - 0.3 * r[idx] / cfg.max_range)
    intensity = np.clip(intensity + rng.normal(0.0, 0.02, size=len(idx)), 0.0, 1.0)

    world_to_sensor = np.linalg.inv(sensor_to_world)
    pts_sensor = pts_world @ world_to_sensor[:3, :3].T + world_to_sensor[:3, 3]
    points = np.concatenate([pts_sensor, intensity[:, None]], axis=1).astype(np.float32)
    hits = np.bincount(hit[is_vehicle], minlength=n_veh).astype(np.int32)[:n_veh]
    return points, hits
