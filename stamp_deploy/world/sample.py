"""The multi-agent sample: what the simulator yields and the OPV2V reader returns.

Conventions (shared by every producer and consumer):

* World frame: right-handed, x east, y north, z up, metres.
* Agent (LiDAR) frame: x forward, y left, z up; its pose is the OPV2V
  ``lidar_pose`` ``[x, y, z, roll, yaw, pitch]`` (metres, degrees).
* Boxes are ``[x, y, z, l, w, h, yaw]``: centre (z at half height), full
  length/width/height in metres, yaw in radians about +z from +x.
* Camera frame: OpenCV (x right, y down, z forward). ``camera_extrinsics``
  map camera points to the LiDAR frame; ``camera_intrinsics`` are pinhole K.
  Cameras are ordered front, right-rear, left-rear, back (OPV2V camera0..3).
* LiDAR points are ``(N, 4)`` float32 ``x, y, z, intensity`` in the agent frame,
  intensity in [0, 1]. The agent's own body is masked.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.pose import relative_transform, transform_boxes, x_to_world

__all__ = ["CAMERA_NAMES", "RoadMap", "AgentFrame", "Scene"]

CAMERA_NAMES = ("front", "right_rear", "left_rear", "back")


@dataclass
class RoadMap:
    """Vector map of the static world (world frame).

    ``roads``: (R, 5) drivable rectangles ``[cx, cy, length, width, yaw]``.
    ``lanes``: (L, 4) lane-marking segments ``[x0, y0, x1, y1]`` (painted lines).
    ``buildings``: (B, 7) boxes ``[x, y, z, l, w, h, yaw]`` (occluders off-road).
    """

    roads: np.ndarray
    lanes: np.ndarray
    buildings: np.ndarray

    def __post_init__(self) -> None:
        self.roads = np.asarray(self.roads, dtype=np.float64).reshape(-1, 5)
        self.lanes = np.asarray(self.lanes, dtype=np.float64).reshape(-1, 4)
        self.buildings = np.asarray(self.buildings, dtype=np.float64).reshape(-1, 7)


@dataclass
class AgentFrame:
    """One connected agent's view of one frame (what its sensors produced)."""

    agent_id: int
    lidar_pose: np.ndarray  # (6,) float64, clean pose
    lidar: np.ndarray  # (N, 4) float32, agent frame
    camera_images: np.ndarray  # (4, H, W, 3) uint8
    camera_intrinsics: np.ndarray  # (4, 3, 3) float32
    camera_extrinsics: np.ndarray  # (4, 4, 4) float32, camera -> lidar
    lidar_hits: np.ndarray  # (V,) int32, points this LiDAR put on each scene vehicle

    def __post_init__(self) -> None:
        self.agent_id = int(self.agent_id)
        self.lidar_pose = np.asarray(self.lidar_pose, dtype=np.float64).reshape(6)
        self.lidar = np.asarray(self.lidar, dtype=np.float32).reshape(-1, 4)
        self.camera_images = np.asarray(self.camera_images, dtype=np.uint8)
        self.camera_intrinsics = np.asarray(self.camera_intrinsics, dtype=np.float32).reshape(-1, 3, 3)
        self.camera_extrinsics = np.asarray(self.camera_extrinsics, dtype=np.float32).reshape(-1, 4, 4)
        self.lidar_hits = np.asarray(self.lidar_hits, dtype=np.int32).reshape(-1)

    @property
    def to_world(self) -> np.ndarray:
        return x_to_world(self.lidar_pose)


@dataclass
class Scene:
    """One multi-agent sample: the world state and every agent's sensor data.

    ``vehicles`` are all dynamic objects in world coordinates, including the
    connected agents themselves (an agent's ``agent_id`` is its vehicle id).
    ``agents[0]`` is the default ego.
    """

    scene_id: int
    timestamp: int
    road_map: RoadMap
    vehicles: np.ndarray  # (V, 7) world boxes
    vehicle_ids: np.ndarray  # (V,) int64
    agents: list[AgentFrame] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.vehicles = np.asarray(self.vehicles, dtype=np.float64).reshape(-1, 7)
        self.vehicle_ids = np.asarray(self.vehicle_ids, dtype=np.int64).reshape(-1)
        if len(self.vehicles) != len(self.vehicle_ids):
            raise ValueError(f"scene {self.scene_id}: {len(self.vehicles)} vehicles but {len(self.vehicle_ids)} ids")
        for a in self.agents:
            if len(a.lidar_hits) != len(self.vehicles):
                raise ValueError(
                    f"scene {self.scene_id}, agent {a.agent_id}: lidar_hits has {len(a.lidar_hits)} entries "
                    f"for {len(self.vehicles)} vehicles"
                )

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def boxes_in(self, agent_index: int, exclude_self: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All scene vehicles in agent ``agent_index``'s frame.

        Returns (boxes (M, 7), ids (M,), indices into ``vehicles`` (M,)). The
        agent's own body is excluded unless ``exclude_self`` is False.
        """
        agent = self.agents[agent_index]
        keep = np.ones(len(self.vehicles), dtype=bool)
        if exclude_self:
            keep &= self.vehicle_ids != agent.agent_id
        idx = np.nonzero(keep)[0]
        world_to_agent = np.linalg.inv(agent.to_world)
        boxes = transform_boxes(self.vehicles[idx], world_to_agent) if len(idx) else np.zeros((0, 7))
        return boxes, self.vehicle_ids[idx], idx

    def relative(self, i: int, j: int) -> np.ndarray:
        """4x4 transform from agent i's frame to agent j's frame (clean poses)."""
        return relative_transform(self.agents[i].lidar_pose, self.agents[j].lidar_pose)
