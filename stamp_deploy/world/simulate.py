"""The simulated collaborative world: one seed -> one multi-agent Scene."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

from .camera import CameraConfig, camera_rig, render
from .lidar import LidarConfig, scan
from .sample import AgentFrame, RoadMap, Scene
from .scene import SceneConfig, StaticWorld, build_static_world, choose_agents, place_vehicles

__all__ = [
    "WorldConfig",
    "SceneLayout",
    "layout_scene",
    "capture",
    "simulate_scene",
    "lidar_pose_of",
    "SIMULATOR_VERSION",
]

# Bump whenever the simulator's output for a given config and seed changes, so
# that caches made by an older simulator are not mistaken for current ones.
SIMULATOR_VERSION = 2


@dataclass(frozen=True)
class WorldConfig:
    """Everything that determines the simulated data, besides the seed."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "WorldConfig":
        try:
            return cls(SceneConfig(**data["scene"]), LidarConfig(**data["lidar"]), CameraConfig(**data["camera"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"invalid world config: {exc}") from None

    def digest(self) -> str:
        """Short stable hash of the configuration: names a dataset cache."""
        payload = {"simulator": SIMULATOR_VERSION, **self.to_dict()}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


def lidar_pose_of(box: np.ndarray, lidar: LidarConfig) -> np.ndarray:
    """OPV2V lidar_pose of a sensor on the roof of vehicle ``box`` (flat world)."""
    x, y, _z, _l, _w, h, yaw = box
    return np.array([x, y, h + lidar.mount_height, 0.0, np.degrees(yaw), 0.0])


@dataclass
class SceneLayout:
    """A scene before any sensor runs: the static world, the vehicles (world boxes), their ids and the CAVs
    (indices into the vehicles, ``agents[0]`` the default ego)."""

    static: StaticWorld
    vehicles: np.ndarray  # (V, 7)
    vehicle_ids: np.ndarray  # (V,) int64
    agents: list[int]

    @property
    def road_map(self) -> RoadMap:
        return RoadMap(self.static.roads, self.static.lanes, self.static.buildings)


def layout_scene(rng: np.random.Generator, cfg: WorldConfig) -> SceneLayout:
    """Draw the layout of a scene from ``rng`` (the scene's own generator, which the sensors then go on using)."""
    for _attempt in range(20):
        static = build_static_world(rng, cfg.scene)
        vehicles = place_vehicles(rng, static, cfg.scene, region_half=cfg.scene.vehicle_region_half)
        if len(vehicles) < cfg.scene.min_vehicles:
            continue
        agents = choose_agents(rng, vehicles, cfg.scene)
        if len(agents) >= cfg.scene.min_agents:
            break
    else:
        raise RuntimeError(f"could not build a scene with {cfg.scene.min_agents} agents in 20 attempts")
    vehicle_ids = rng.permutation(np.arange(100, 100 + 10 * len(vehicles), 10))[: len(vehicles)] + rng.integers(0, 10)
    return SceneLayout(static, vehicles, vehicle_ids, agents)


def capture(
    cfg: WorldConfig, layout: SceneLayout, vehicles: np.ndarray, a: int, rng: np.random.Generator
) -> AgentFrame:
    """CAV ``a``'s LiDAR sweep and camera images of the world with ``vehicles`` (its own box among them),
    the sensors' noise drawn from ``rng``."""
    from ..geometry.pose import x_to_world

    static = layout.static
    k, ext = camera_rig(cfg.camera)
    pose = lidar_pose_of(vehicles[a], cfg.lidar)
    to_world = x_to_world(pose)
    points, hits = scan(cfg.lidar, to_world, vehicles, a, static.buildings, static.roads, static.lanes, rng)
    images = render(
        cfg.camera, to_world, vehicles, layout.vehicle_ids, a, static.buildings, static.roads, static.lanes, rng
    )
    return AgentFrame(int(layout.vehicle_ids[a]), pose, points, images, k, ext, hits)


def simulate_scene(seed: int, cfg: WorldConfig | None = None, timestamp: int = 0) -> Scene:
    """Build the scene of ``seed`` and run every CAV's LiDAR and cameras."""
    cfg = cfg or WorldConfig()
    rng = np.random.default_rng(seed)
    try:
        layout = layout_scene(rng, cfg)
    except RuntimeError as exc:
        raise RuntimeError(f"seed {seed}: {exc}") from None
    frames = [capture(cfg, layout, layout.vehicles, a, rng) for a in layout.agents]
    return Scene(int(seed), int(timestamp), layout.road_map, layout.vehicles, layout.vehicle_ids, frames)
