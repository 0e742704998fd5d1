"""Per-agent labels: boxes in range and BEV rasters (static road/lane, dynamic vehicle).

Rasters are computed from the scene's vector map for any FeatureSpec grid,
so models with different extents and resolutions get exact labels of their
own. Cell ``[r, c]`` is classified by its centre (see :mod:`stamp_deploy.spec`).
"""

from __future__ import annotations

import numpy as np

from ..spec import FeatureSpec
from .raycast import near_lane, on_road
from .sample import Scene

__all__ = [
    "STATIC_CLASSES",
    "DYNAMIC_CLASSES",
    "cell_centres_world",
    "bev_static",
    "bev_dynamic",
    "boxes_in_extent",
    "visible_boxes",
]

STATIC_CLASSES = ("background", "road", "lane")
DYNAMIC_CLASSES = ("background", "vehicle")


def _cell_centres(spec: FeatureSpec) -> np.ndarray:
    xs, ys = spec.cell_centers()
    gx, gy = np.meshgrid(np.asarray(xs), np.asarray(ys), indexing="ij")
    return np.stack([gx, gy], axis=-1).reshape(-1, 2)


def cell_centres_world(scene: Scene, agent_index: int, spec: FeatureSpec) -> np.ndarray:
    """(H*W, 2) world xy of the grid cell centres of an agent's FeatureSpec."""
    local = _cell_centres(spec)
    m = scene.agents[agent_index].to_world
    return local @ m[:2, :2].T + m[:2, 3]


def bev_static(scene: Scene, agent_index: int, spec: FeatureSpec) -> np.ndarray:
    """(H, W) uint8 class ids: 0 background, 1 road, 2 lane marking (drawn over road).

    A lane cell is one whose centre lies within half a cell (at least 0.15 m)
    of a painted line, so lines stay visible at any resolution.
    """
    xy = cell_centres_world(scene, agent_index, spec)
    road = on_road(xy, scene.road_map.roads)
    half = max(0.15, 0.5 * min(spec.metres_per_cell))
    lane = near_lane(xy, scene.road_map.lanes, half_width=half) & road
    out = np.where(lane, 2, np.where(road, 1, 0)).astype(np.uint8)
    return out.reshape(spec.height, spec.width)


def bev_dynamic(scene: Scene, agent_index: int, spec: FeatureSpec, exclude_self: bool = True) -> np.ndarray:
    """(H, W) uint8 class ids: 0 background, 1 vehicle (cell centre inside a footprint)."""
    local = _cell_centres(spec)
    boxes, _, _ = scene.boxes_in(agent_index, exclude_self=exclude_self)
    occ = np.zeros(len(local), dtype=bool)
    for x, y, _z, l, w, _h, yaw in boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = local[:, 0] - x, local[:, 1] - y
        occ |= (np.abs(c * dx + s * dy) <= l / 2) & (np.abs(-s * dx + c * dy) <= w / 2)
    return occ.astype(np.uint8).reshape(spec.height, spec.width)


def boxes_in_extent(boxes: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    """(M,) bool: box centres inside the FeatureSpec's metric extent."""
    b = np.asarray(boxes).reshape(-1, 7)
    return (b[:, 0] >= spec.x_min) & (b[:, 0] < spec.x_max) & (b[:, 1] >= spec.y_min) & (b[:, 1] < spec.y_max)


def visible_boxes(
    scene: Scene, ego_index: int, spec: FeatureSpec, agent_indices=None, min_points: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Detection ground truth in the ego frame (docs/design.md, section Labels and ground truth).

    The union of the vehicles hit by at least ``min_points`` LiDAR points of any
    agent in ``agent_indices`` (default: all agents of the scene), whose centre
    lies inside the ego's extent. The ego itself is excluded. Returns (boxes, ids).
    """
    agents = range(scene.num_agents) if agent_indices is None else agent_indices
    boxes, ids, idx = scene.boxes_in(ego_index)
    hits = np.zeros(len(scene.vehicles), dtype=np.int64)
    for a in agents:
        hits = np.maximum(hits, scene.agents[a].lidar_hits)
    keep = (hits[idx] >= min_points) & boxes_in_extent(boxes, spec)
    return boxes[keep], ids[keep]
