"""The agent-model interface (docs/design.md, section Contracts) and its zoo implementation.

An agent model is an encoder E, a fusion layer U and a decoder D plus the
FeatureSpec of its BEV feature. Everything that consumes models (training,
evaluation, adapter fitting) talks to this interface only, so a user's model
that implements the same methods is usable everywhere a zoo model is:

* ``feature_spec``: the FeatureSpec of ``encode``'s output;
* ``encode(batch) -> (A, C, H, W)``: every agent's BEV feature in its own frame;
* ``fuse(features, batch, poses=None) -> (B, C, H, W)``: warp the agents of each
  scene into its ego's frame (with ``poses``, possibly noisy, else the clean
  ones), drop agents beyond the communication range, fuse;
* ``decode(fused) -> dict``: the task head's raw outputs;
* ``loss(output, batch) -> (total, parts)``: the task loss against the batch's labels;
* ``predict(output) -> list``: per-scene predictions;
* ``metric()`` / ``update_metric(acc, predictions, batch)`` / ``main_metric``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch
from torch import nn

from ..geometry.warp import warp_batch_to_egos
from ..spec import FeatureSpec

__all__ = ["AgentModelInterface", "AgentModel", "FeatureBatch", "check_agent_model", "ego_only", "select_agents"]

REQUIRED = ("feature_spec", "encode", "fuse", "decode", "loss", "predict", "metric", "update_metric", "main_metric")


@runtime_checkable
class AgentModelInterface(Protocol):
    feature_spec: FeatureSpec
    main_metric: str

    def encode(self, batch) -> torch.Tensor: ...
    def fuse(self, features: torch.Tensor, batch, poses=None) -> torch.Tensor: ...
    def decode(self, fused: torch.Tensor) -> dict: ...
    def loss(self, output: dict, batch) -> tuple[torch.Tensor, dict]: ...
    def predict(self, output: dict) -> list: ...
    def metric(self): ...
    def update_metric(self, acc, predictions: list, batch) -> None: ...


@dataclass
class FeatureBatch:
    """What ``fuse``, ``loss`` and ``update_metric`` read from a batch whose
    features were computed elsewhere (cached, adapted, reverted)."""

    scenes: list
    record_len: torch.Tensor
    lidar_pose: torch.Tensor

    @property
    def num_agents(self) -> int:
        return int(self.record_len.sum())

    @classmethod
    def of_scenes(cls, scenes: Sequence) -> "FeatureBatch":
        ss = list(scenes)
        return cls(
            scenes=ss,
            record_len=torch.tensor([s.num_agents for s in ss], dtype=torch.long),
            lidar_pose=torch.from_numpy(np.stack([a.lidar_pose for s in ss for a in s.agents])),
        )

    @classmethod
    def of_agents(cls, batch, keep: list[int]) -> "FeatureBatch":
        """The agents ``keep`` (ego first) of a one-scene batch."""
        if len(batch.scenes) != 1:
            raise ValueError(f"of_agents selects within one scene; the batch has {len(batch.scenes)}")
        return cls(batch.scenes, torch.tensor([len(keep)]), batch.lidar_pose[keep])


def check_agent_model(model, where: str = "model") -> None:
    """Raise TypeError naming what is missing when ``model`` does not implement the interface."""
    missing = [name for name in REQUIRED if not hasattr(model, name)]
    if missing:
        raise TypeError(f"{where} does not implement the agent-model interface: missing {', '.join(missing)}")
    if not isinstance(model.feature_spec, FeatureSpec):
        raise TypeError(
            f"{where}.feature_spec must be a stamp_deploy.spec.FeatureSpec, got {type(model.feature_spec).__name__}"
        )
    not_callable = [name for name in REQUIRED[1:-1] if not callable(getattr(model, name))]
    if not_callable:
        raise TypeError(f"{where}: {', '.join(not_callable)} must be callable")


def select_agents(batch, keep: Sequence[int]):
    """The agents ``keep`` of a SceneBatch (sensor data, calibration and poses, in that order).

    Every agent is alone in ``record_len`` (all an encoder needs, and each
    scene's ego alone for :func:`ego_only`); ``scenes`` is carried over unchanged.
    """
    from ..world.loader import SceneBatch

    index = torch.as_tensor(list(keep), dtype=torch.long)
    agent_col = batch.points[:, 0].long()
    remap = torch.full((batch.num_agents,), -1, dtype=torch.long)
    remap[index] = torch.arange(len(index))
    sel = remap[agent_col] >= 0
    points = batch.points[sel].clone()
    points[:, 0] = remap[agent_col[sel]].to(points.dtype)
    return SceneBatch(
        scenes=batch.scenes,
        record_len=torch.ones(len(index), dtype=torch.long),
        lidar_pose=batch.lidar_pose[index],
        points=points,
        images=batch.images[index],
        intrinsics=batch.intrinsics[index],
        extrinsics=batch.extrinsics[index],
    )


def ego_only(batch):
    """The same batch with only each scene's ego (non-collaborative view)."""
    starts = torch.cumsum(batch.record_len, 0) - batch.record_len
    return select_agents(batch, starts.tolist())


class AgentModel(nn.Module):
    """A zoo agent: encoder + fusion + head composed from a card."""

    def __init__(
        self,
        name: str,
        modality: str,
        task: str,
        feature_spec: FeatureSpec,
        encoder: nn.Module,
        fusion: nn.Module,
        head: nn.Module,
        comm_range: float = 70.0,
    ):
        super().__init__()
        self.name = name
        self.modality = modality
        self.task = task
        self.feature_spec = feature_spec
        self.encoder = encoder
        self.fusion = fusion
        self.head = head
        self.comm_range = float(comm_range)

    @property
    def main_metric(self) -> str:
        return self.head.main_metric

    # -- the interface -------------------------------------------------------
    def encode(self, batch) -> torch.Tensor:
        return self.encoder(batch)

    def in_range(self, poses: np.ndarray, record_len) -> torch.Tensor:
        """(A,) bool: agent within the communication range of its scene's ego."""
        keep = np.ones(len(poses), dtype=bool)
        start = 0
        for n in record_len.tolist():
            d = np.hypot(*(poses[start : start + n, :2] - poses[start, :2]).T)
            keep[start : start + n] = d <= self.comm_range
            start += n
        return torch.from_numpy(keep)

    def to_ego(self, features: torch.Tensor, batch, poses=None) -> torch.Tensor:
        """Every agent's feature warped into its scene's ego frame (with ``poses``, possibly noisy),
        agents beyond the communication range zeroed: what the fusion layer receives."""
        poses = batch.lidar_pose.numpy() if poses is None else np.asarray(poses, dtype=np.float64)
        warped = warp_batch_to_egos(features, poses, batch.record_len, self.feature_spec)
        mask = self.in_range(batch.lidar_pose.numpy(), batch.record_len).to(device=warped.device, dtype=warped.dtype)
        return warped * mask[:, None, None, None]

    def fuse(self, features: torch.Tensor, batch, poses=None) -> torch.Tensor:
        return self.fusion(self.to_ego(features, batch, poses), batch.record_len)

    def decode(self, fused: torch.Tensor) -> dict:
        return self.head(fused)

    def loss(self, output: dict, batch) -> tuple[torch.Tensor, dict]:
        return self.head.loss(output, self.head.targets(batch.scenes, [0] * len(batch.scenes)))

    def predict(self, output: dict) -> list:
        return self.head.predict(output)

    def metric(self):
        return self.head.metric()

    def update_metric(self, acc, predictions: list, batch) -> None:
        self.head.update_metric(acc, predictions, batch.scenes, [0] * len(batch.scenes))

    # -- convenience -----------------------------------------------------------
    def forward(self, batch, poses=None, collaborate: bool = True) -> dict:
        if not collaborate:
            batch = ego_only(batch)
            poses = None
        return self.decode(self.fuse(self.encode(batch), batch, poses))
