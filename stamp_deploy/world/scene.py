"""Procedural scenes: road network, occluding buildings, vehicles on lanes, CAVs.

Everything is drawn from one ``numpy.random.Generator`` so a scene is a pure
function of its seed. The layout is built axis-aligned in a *map frame* and
then rotated by a random global heading, so roads and vehicles take every
orientation in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "SceneConfig",
    "Road",
    "StaticWorld",
    "build_static_world",
    "place_vehicles",
    "choose_agents",
    "VEHICLE_CLASSES",
]

LANE_WIDTH = 3.5
PARKING_OFFSET = 1.3  # centre of the parking strip beyond the road edge (m)
BUILDING_SETBACK = 3.2  # buildings keep this far from any road edge (m)

# (name, probability, (l range), (w range), (h range)) in metres, full sizes.
VEHICLE_CLASSES = (
    ("car", 0.62, (4.0, 4.9), (1.75, 2.0), (1.4, 1.6)),
    ("suv", 0.25, (4.6, 5.2), (1.9, 2.15), (1.65, 1.95)),
    ("van", 0.12, (5.0, 6.0), (2.0, 2.2), (2.0, 2.6)),
    ("truck", 0.06, (8.0, 11.0), (2.4, 2.6), (3.0, 3.6)),
)


@dataclass(frozen=True)
class SceneConfig:
    """Knobs of the scene generator (sizes in metres)."""

    map_half_size: float = 80.0
    vehicle_region_half: float = 60.0  # traffic is placed in this square around the map centre
    parked_fraction: float = 0.3  # share of vehicles parked at the kerb (strong mutual occlusion)
    min_vehicles: int = 10
    max_vehicles: int = 40
    min_agents: int = 2
    max_agents: int = 5
    agent_min_gap: float = 8.0
    agent_max_gap: float = 40.0  # every CAV within this distance of the first one
    comm_range: float = 70.0  # OPV2V's delta: all CAVs pairwise within range
    building_attempts: int = 260
    max_buildings: int = 36

    def __post_init__(self) -> None:
        if not (1 <= self.min_agents <= self.max_agents):
            raise ValueError(
                f"SceneConfig: need 1 <= min_agents <= max_agents, got {self.min_agents}, {self.max_agents}"
            )
        if not (self.max_agents <= self.min_vehicles <= self.max_vehicles):
            raise ValueError("SceneConfig: need max_agents <= min_vehicles <= max_vehicles")
        if self.agent_max_gap > self.comm_range:
            raise ValueError("SceneConfig: agent_max_gap must not exceed comm_range")


@dataclass(frozen=True)
class Road:
    """An axis-aligned road in the map frame.

    ``axis`` 0 runs along map x at ``y = offset``; axis 1 runs along map y at
    ``x = offset``. It spans ``[start, end]`` along its axis and has
    ``lanes_per_dir`` lanes in each direction (right-hand traffic).
    """

    axis: int
    offset: float
    start: float
    end: float
    lanes_per_dir: int

    @property
    def width(self) -> float:
        return 2 * self.lanes_per_dir * LANE_WIDTH

    def rect(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) in the map frame."""
        hw = self.width / 2
        if self.axis == 0:
            return (self.start, self.offset - hw, self.end, self.offset + hw)
        return (self.offset - hw, self.start, self.offset + hw, self.end)


@dataclass
class StaticWorld:
    """The static part of a scene, already in the world frame."""

    roads: np.ndarray  # (R, 5) [cx, cy, length, width, yaw]
    lanes: np.ndarray  # (L, 4) segments
    buildings: np.ndarray  # (B, 7) boxes
    lane_paths: list  # [(origin (2,), direction (2,), length)] drivable lane centre lines
    parking_paths: list  # same, for the kerbside parking strips
    map_road_list: list  # the Road objects (map frame), for placement bookkeeping
    rotation: float  # map -> world heading (rad)


def _layout(rng: np.random.Generator, half: float) -> list[Road]:
    kind = rng.choice(["straight", "cross", "tee", "grid"], p=[0.2, 0.35, 0.2, 0.25])
    n = lambda: int(rng.choice([1, 2], p=[0.45, 0.55]))  # noqa: E731
    roads = [Road(0, 0.0, -half, half, n())]
    if kind == "cross":
        roads.append(Road(1, float(rng.uniform(-15, 15)), -half, half, n()))
    elif kind == "tee":
        sign = rng.choice([-1.0, 1.0])
        lo, hi = (0.0, half) if sign > 0 else (-half, 0.0)
        roads.append(Road(1, float(rng.uniform(-20, 20)), lo, hi, n()))
    elif kind == "grid":
        gap = float(rng.uniform(45, 60))
        roads.append(Road(0, gap, -half, half, 1))
        roads.append(Road(1, float(rng.uniform(-30, -10)), -half, half, n()))
        roads.append(Road(1, float(rng.uniform(15, 35)), -half, half, 1))
    return roads


def _crossings(road: Road, roads: list[Road]) -> list[tuple[float, float]]:
    """Intervals along ``road``'s axis covered by perpendicular roads."""
    out = []
    for other in roads:
        if other.axis == road.axis:
            continue
        lo, hi = other.start, other.end
        if lo - road.width / 2 <= road.offset <= hi + road.width / 2:
            hw = other.width / 2
            out.append((other.offset - hw, other.offset + hw))
    return out


def _subtract(interval: tuple[float, float], holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    pieces = [interval]
    for h0, h1 in holes:
        nxt = []
        for a, b in pieces:
            if h1 <= a or h0 >= b:
                nxt.append((a, b))
                continue
            if h0 > a:
                nxt.append((a, h0))
            if h1 < b:
                nxt.append((h1, b))
        pieces = nxt
    return [(a, b) for a, b in pieces if b - a > 0.5]


def _dashes(a: float, b: float, dash: float = 3.0, gap: float = 6.0) -> list[tuple[float, float]]:
    out, s = [], a
    while s < b:
        out.append((s, min(s + dash, b)))
        s += dash + gap
    return out


def _markings(road: Road, roads: list[Road]) -> list[tuple[float, float, float, float]]:
    """Lane-marking segments of a road in the map frame, open at intersections."""
    pieces = _subtract((road.start, road.end), _crossings(road, roads))
    segs = []

    def seg(along0: float, along1: float, lateral: float) -> None:
        if road.axis == 0:
            segs.append((along0, road.offset + lateral, along1, road.offset + lateral))
        else:
            segs.append((road.offset + lateral, along0, road.offset + lateral, along1))

    n = road.lanes_per_dir
    for a, b in pieces:
        seg(a, b, 0.0)  # centre line (solid)
        seg(a, b, road.width / 2 - 0.3)  # edge lines (solid)
        seg(a, b, -road.width / 2 + 0.3)
        for k in range(1, n):  # lane separators (dashed)
            for da, db in _dashes(a, b):
                seg(da, db, k * LANE_WIDTH)
                seg(da, db, -k * LANE_WIDTH)
    return segs


def _rects_overlap(a, b, margin: float = 0.0) -> bool:
    return not (a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1])


def _buildings(rng: np.random.Generator, roads: list[Road], cfg: SceneConfig) -> list[tuple[float, ...]]:
    """Buildings and walls off-road (map frame boxes, yaw 0)."""
    half = cfg.map_half_size
    road_rects = [r.rect() for r in roads]
    placed: list[tuple[float, float, float, float]] = []
    boxes = []
    for _ in range(cfg.building_attempts):
        if len(boxes) >= cfg.max_buildings:
            break
        if rng.random() < 0.25:  # a wall or fence along a road
            road = roads[int(rng.integers(len(roads)))]
            side = rng.choice([-1.0, 1.0])
            lat = road.offset + side * (road.width / 2 + rng.uniform(BUILDING_SETBACK, BUILDING_SETBACK + 2.5))
            length, thick, height = rng.uniform(8, 30), rng.uniform(0.3, 0.6), rng.uniform(1.8, 3.2)
            along = rng.uniform(road.start, road.end)
            if road.axis == 0:
                cx, cy, l, w = along, lat, length, thick
            else:
                cx, cy, l, w = lat, along, thick, length
        else:
            cx, cy = rng.uniform(-half, half, size=2)
            l, w = rng.uniform(8, 30), rng.uniform(8, 24)
            height = rng.uniform(5, 24)
        rect = (cx - l / 2, cy - w / 2, cx + l / 2, cy + w / 2)
        if any(_rects_overlap(rect, rr, margin=BUILDING_SETBACK - 0.2) for rr in road_rects):
            continue
        if any(_rects_overlap(rect, p, margin=1.0) for p in placed):
            continue
        placed.append(rect)
        boxes.append((cx, cy, height / 2, l, w, height, 0.0))
    return boxes


def _rotate_xy(xy: np.ndarray, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return xy @ np.array([[c, s], [-s, c]])


def _path(road: Road, lateral: float, direction: float, theta: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A straight path along ``road`` at ``lateral`` metres right of its centre line
    for traffic in ``direction`` (+1 along the axis, -1 against it; right-hand
    traffic), as (origin, unit direction, length) in the world frame."""
    start_along = road.start if direction > 0 else road.end
    if road.axis == 0:
        origin, d = np.array([start_along, road.offset - direction * lateral]), np.array([direction, 0.0])
    else:
        origin, d = np.array([road.offset + direction * lateral, start_along]), np.array([0.0, direction])
    return _rotate_xy(origin[None], theta)[0], _rotate_xy(d[None], theta)[0], road.end - road.start


def build_static_world(rng: np.random.Generator, cfg: SceneConfig) -> StaticWorld:
    roads = _layout(rng, cfg.map_half_size)
    theta = float(rng.uniform(-np.pi, np.pi))

    road_rows = []
    lane_paths = []
    parking_paths = []
    for r in roads:
        x0, y0, x1, y1 = r.rect()
        length, width = (x1 - x0, y1 - y0) if r.axis == 0 else (y1 - y0, x1 - x0)
        centre = _rotate_xy(np.array([[(x0 + x1) / 2, (y0 + y1) / 2]]), theta)[0]
        road_rows.append((centre[0], centre[1], length, width, theta + (0.0 if r.axis == 0 else np.pi / 2)))
        for k in range(r.lanes_per_dir):
            for direction in (1.0, -1.0):
                lane_paths.append(_path(r, (k + 0.5) * LANE_WIDTH, direction, theta))
        # kerbside parking strips just outside both road edges
        for direction in (1.0, -1.0):
            parking_paths.append(_path(r, r.width / 2 + PARKING_OFFSET, direction, theta))

    segs = [s for r in roads for s in _markings(r, roads)]
    lanes = np.asarray(segs, dtype=np.float64).reshape(-1, 4)
    if len(lanes):
        lanes = np.concatenate([_rotate_xy(lanes[:, :2], theta), _rotate_xy(lanes[:, 2:], theta)], axis=1)
    b = np.asarray(_buildings(rng, roads, cfg), dtype=np.float64).reshape(-1, 7)
    if len(b):
        b[:, :2] = _rotate_xy(b[:, :2], theta)
        b[:, 6] = theta
    return StaticWorld(
        np.asarray(road_rows, dtype=np.float64).reshape(-1, 5), lanes, b, lane_paths, parking_paths, roads, theta
    )


def _vehicle_size(rng: np.random.Generator) -> tuple[float, float, float]:
    probs = np.array([c[1] for c in VEHICLE_CLASSES])
    cls = VEHICLE_CLASSES[int(rng.choice(len(VEHICLE_CLASSES), p=probs / probs.sum()))]
    return tuple(float(rng.uniform(*rng_)) for rng_ in cls[2:])  # type: ignore[return-value]


def place_vehicles(rng: np.random.Generator, world: StaticWorld, cfg: SceneConfig, region_half: float) -> np.ndarray:
    """Vehicles near the map centre, moving on lanes or parked at the kerb: (V, 7) world boxes.

    Positions are uniform over the total lane (or parking strip) length inside
    ``region_half``; a vehicle is rejected if its footprint circle meets
    another one's, so crossing traffic never interpenetrates. Parked vehicles
    are rejected where the strip runs into a crossing road.
    """
    from .raycast import on_road

    target = int(rng.integers(cfg.min_vehicles, cfg.max_vehicles + 1))
    boxes: list[tuple[float, ...]] = []
    pools = [(world.lane_paths, 0.15), (world.parking_paths, 0.1)]
    weights = [np.array([p[2] for p in pool]) for pool, _ in pools]
    roads = world.roads
    for _ in range(target * 30):
        if len(boxes) >= target:
            break
        parked = bool(world.parking_paths) and rng.random() < cfg.parked_fraction
        paths, lateral_sd = pools[1] if parked else pools[0]
        lengths = weights[1] if parked else weights[0]
        k = int(rng.choice(len(paths), p=lengths / lengths.sum()))
        origin, d, length = paths[k]
        s = rng.uniform(0, length)
        xy = origin + d * s + np.array([-d[1], d[0]]) * rng.normal(0, lateral_sd)
        if np.max(np.abs(xy)) > region_half:
            continue
        if parked and on_road(xy[None], roads)[0]:
            continue
        l, w, h = _vehicle_size(rng)
        if parked and l > 6.5:
            continue
        radius = 0.5 * np.hypot(l, w)
        ok = True
        for b in boxes:
            if np.hypot(b[0] - xy[0], b[1] - xy[1]) < radius + 0.5 * np.hypot(b[3], b[4]) + (0.3 if parked else 0.8):
                ok = False
                break
        if not ok:
            continue
        yaw = np.arctan2(d[1], d[0]) + np.radians(rng.normal(0, 1.0 if parked else 2.0))
        boxes.append((xy[0], xy[1], h / 2, l, w, h, float(np.arctan2(np.sin(yaw), np.cos(yaw)))))
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 7)


def choose_agents(rng: np.random.Generator, vehicles: np.ndarray, cfg: SceneConfig) -> list[int]:
    """Indices of the connected agents (CAVs) among ``vehicles``.

    Only cars and SUVs (length < 5.3 m) drive as CAVs. The first CAV is near
    the map centre; every other lies between ``agent_min_gap`` and
    ``agent_max_gap`` of it and within ``comm_range`` of all others.
    """
    n_target = int(rng.integers(cfg.min_agents, cfg.max_agents + 1))
    eligible = np.nonzero(vehicles[:, 3] < 5.3)[0]
    if len(eligible) == 0:
        return []
    centre_dist = np.hypot(vehicles[eligible, 0], vehicles[eligible, 1])
    near = eligible[np.argsort(centre_dist)[: max(3, len(eligible) // 3)]]
    first = int(rng.choice(near))
    chosen = [first]
    order = rng.permutation(eligible)
    for idx in order:
        if len(chosen) >= n_target:
            break
        if idx in chosen:
            continue
        p = vehicles[idx, :2]
        d_first = np.hypot(*(p - vehicles[first, :2]))
        if not (cfg.agent_min_gap <= d_first <= cfg.agent_max_gap):
            continue
        if all(np.hypot(*(p - vehicles[c, :2])) <= cfg.comm_range for c in chosen):
            chosen.append(int(idx))
    return chosen
