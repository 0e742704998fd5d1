"""torch side of the world data: a Dataset over any Sequence[Scene] and the
multi-agent collate (variable number of agents per scene)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .sample import Scene

__all__ = ["WorldDataset", "SceneBatch", "collate_scenes"]


class WorldDataset(Dataset):
    """torch Dataset of multi-agent scenes (any Sequence[Scene] works as source,
    e.g. :class:`SceneShards` or an OPV2V folder reader)."""

    def __init__(self, source: Sequence[Scene]):
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> Scene:
        return self.source[i]


@dataclass
class SceneBatch:
    """A batch of scenes with a variable number of agents each.

    Agents of all scenes are concatenated; ``record_len[b]`` agents belong to
    scene b, the first of them being its ego.
    """

    scenes: list[Scene]
    record_len: torch.Tensor  # (B,) int64
    lidar_pose: torch.Tensor  # (A, 6) float64, clean poses
    points: torch.Tensor  # (P, 5) float32: agent index, x, y, z, intensity
    images: torch.Tensor  # (A, 4, H, W, 3) uint8
    intrinsics: torch.Tensor  # (A, 4, 3, 3)
    extrinsics: torch.Tensor  # (A, 4, 4, 4)

    @property
    def num_agents(self) -> int:
        return int(self.record_len.sum())


def collate_scenes(scenes: list[Scene]) -> SceneBatch:
    agents = [a for s in scenes for a in s.agents]
    pts = [np.concatenate([np.full((len(a.lidar), 1), k, np.float32), a.lidar], axis=1) for k, a in enumerate(agents)]
    return SceneBatch(
        scenes=list(scenes),
        record_len=torch.tensor([s.num_agents for s in scenes], dtype=torch.int64),
        lidar_pose=torch.from_numpy(np.stack([a.lidar_pose for a in agents])),
        points=torch.from_numpy(np.concatenate(pts) if pts else np.zeros((0, 5), np.float32)),
        images=torch.from_numpy(np.stack([a.camera_images for a in agents])),
        intrinsics=torch.from_numpy(np.stack([a.camera_intrinsics for a in agents])),
        extrinsics=torch.from_numpy(np.stack([a.camera_extrinsics for a in agents])),
    )
