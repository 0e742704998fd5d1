"""Run an agent model over a split: non-collaborative or collaborative, with pose noise."""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from ..geometry.pose import PoseNoise
from ..geometry.warp import resize_features
from ..world.loader import collate_scenes
from .agent import FeatureBatch

__all__ = ["noisy_poses", "evaluate_model", "scene_features", "plain_metrics", "fuse_predict"]


def scene_features(model, batch, neighbour_model=None) -> torch.Tensor:
    """(A, C, H, W) features the ego's fusion receives, in the senders' frames.

    Homogeneous collaboration: every agent runs ``model``. With
    ``neighbour_model``, the non-ego agents run that model instead and their
    raw features are resized onto ``model``'s FeatureSpec without any
    alignment (the paper's "collaboration without CFA").
    """
    own = model.encode(batch)
    if neighbour_model is None:
        return own
    other = resize_features(neighbour_model.encode(batch), neighbour_model.feature_spec, model.feature_spec)
    egos = (torch.cumsum(batch.record_len, 0) - batch.record_len).long()
    mixed = other.clone()
    mixed[egos] = own[egos]
    return mixed


def fuse_predict(model, batch, own: torch.Tensor, received: Sequence, ego_pose: np.ndarray):
    """(The prediction, the agents' batch) of ``model`` on agent 0 of the one-scene ``batch`` fusing ``received``
    ((agent index, local feature (1, C, H, W), header pose) each) after its own feature ``own`` (1, C, H, W)."""
    keep = [0] + [k for k, _, _ in received]
    x = torch.cat([own] + [f for _, f, _ in received])
    poses = np.stack([ego_pose] + [p for _, _, p in received])
    sub = FeatureBatch.of_agents(batch, keep)
    return model.predict(model.decode(model.fuse(x, sub, poses))), sub


def noisy_poses(batch, noise: PoseNoise) -> np.ndarray:
    """(A, 6) poses of a batch with seeded noise per (scene, agent); clean when sigma is 0."""
    poses = batch.lidar_pose.numpy().copy()
    if not noise.enabled:
        return poses
    k = 0
    for s in batch.scenes:
        for a in s.agents:
            poses[k] = noise.apply(poses[k], frame_key=s.scene_id, agent_id=a.agent_id)
            k += 1
    return poses


@torch.no_grad()
def evaluate_model(
    model,
    scenes: Sequence,
    collaborate: bool = True,
    sigma: float = 0.0,
    seed: int = 0,
    batch_size: int = 4,
    progress: Callable[[int], None] | None = None,
    neighbour_model=None,
) -> dict:
    """Metrics of ``model`` (agent-model interface) as ego of every scene.

    Pose noise (``sigma`` m on x, y and ``sigma`` deg on yaw) perturbs the
    poses used to warp shared features; labels keep the clean poses. With
    ``neighbour_model`` the other agents run that model (see :func:`scene_features`).
    """
    model.eval()
    acc = model.metric()
    noise = PoseNoise(sigma, seed=seed)
    for i in range(0, len(scenes), batch_size):
        batch = collate_scenes([scenes[j] for j in range(i, min(i + batch_size, len(scenes)))])
        if collaborate:
            feats = scene_features(model, batch, neighbour_model)
            output = model.decode(model.fuse(feats, batch, noisy_poses(batch, noise)))
        else:
            output = model(batch, collaborate=False)
        model.update_metric(acc, model.predict(output), batch)
        if progress:
            progress(len(batch.scenes))
    return plain_metrics(acc.compute())


def plain_metrics(d: dict) -> dict:
    """Metric values as plain floats (JSON-ready)."""
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}
