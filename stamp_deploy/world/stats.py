"""Measurements of the world itself: does collaboration matter in it?

For every agent as ego, counts the ground-truth vehicles whose centre lies in
its extent, and how many of them its own LiDAR hits (>= ``min_points``)
versus how many any agent of the scene hits. The gap between the two is what
collaboration can recover.
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from ..spec import FeatureSpec
from .labels import boxes_in_extent
from .sample import Scene

__all__ = ["coverage"]


def coverage(
    scenes: Iterable[Scene], spec: FeatureSpec, min_points: int = 1, progress: Callable[[int], None] | None = None
) -> dict:
    total = own = union = 0
    frames = agents = 0
    points = []
    for s in scenes:
        frames += 1
        for ego in range(s.num_agents):
            agents += 1
            boxes, _ids, idx = s.boxes_in(ego)
            inside = idx[boxes_in_extent(boxes, spec)]
            hits_own = s.agents[ego].lidar_hits[inside]
            hits_any = np.max(np.stack([a.lidar_hits[inside] for a in s.agents]), axis=0) if len(inside) else hits_own
            total += len(inside)
            own += int((hits_own >= min_points).sum())
            union += int((hits_any >= min_points).sum())
            points.append(len(s.agents[ego].lidar))
        if progress:
            progress(1)
    return {
        "frames": frames,
        "ego_views": agents,
        "gt_vehicles_in_extent": total,
        "seen_by_own_lidar": own,
        "seen_by_any_agent_lidar": union,
        "own_fraction": own / total if total else float("nan"),
        "union_fraction": union / total if total else float("nan"),
        "mean_points_per_sweep": float(np.mean(points)) if points else float("nan"),
        "min_points": min_points,
        "extent": list(spec.extent),
    }
