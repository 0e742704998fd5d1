"""Late fusion: share boxes, not features.

Every CAV runs its own full model on its own sensors, alone (the model's
non-collaborative path: its encoder, its fusion layer over itself, its
decoder). The ego receives each neighbour's boxes with the neighbour's pose,
moves them into its own frame with the relative transform ``inv(T_ego) T_k``
of the (possibly noisy) poses, and merges them with its own boxes by rotated
BEV NMS over the pooled scores. Two kinds of received boxes are dropped
first: those whose centre falls outside the ego's evaluated extent (its
FeatureSpec, the range its own output and the ground truth cover), and the
neighbours' detections of the ego itself (boxes whose footprint covers the
ego's own position: the ego knows where it is, and it is not an object to
report; left in, they are confident false positives that cost late fusion
about 0.08 AP). CAVs beyond the communication range send nothing. Nothing is trained; heterogeneous models interoperate because boxes
are the same whatever produced them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..geometry.boxes import rotated_nms
from ..geometry.pose import relative_transform, transform_boxes
from ..spec import FeatureSpec
from ..world.labels import boxes_in_extent

__all__ = ["single_agent_predictions", "boxes_to_ego", "covers_origin", "late_fusion"]


@torch.no_grad()
def single_agent_predictions(model, features: torch.Tensor) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every CAV's own boxes and scores, in its own frame, from its ``features`` (A, C, H, W) alone."""
    n = features.shape[0]
    return model.predict(model.decode(model.fusion(features, torch.ones(n, dtype=torch.long))))


def boxes_to_ego(boxes: np.ndarray, pose: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """(M, 7) boxes from the frame of the agent at ``pose`` into the frame of the agent at ``ego_pose``."""
    return transform_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 7), relative_transform(pose, ego_pose))


def covers_origin(boxes: np.ndarray) -> np.ndarray:
    """(M,) bool: the BEV footprint of each (M, 7) box contains the frame's origin (the ego's own position)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    dx, dy = -b[:, 0], -b[:, 1]  # the origin relative to the box centre, then in the box's own axes
    return (np.abs(c * dx + s * dy) <= b[:, 3] / 2) & (np.abs(-s * dx + c * dy) <= b[:, 4] / 2)


def late_fusion(
    predictions: Sequence[tuple[np.ndarray, np.ndarray]],
    poses: np.ndarray,
    nms_iou: float,
    extent: FeatureSpec | None = None,
    comm_range: float = 70.0,
    max_out: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merged ``(boxes (M, 7), scores (M,))`` in the frame of CAV 0 (the ego), by descending score.

    ``predictions[k]`` are CAV k's boxes in its own frame; ``poses`` (K, 6) the
    poses used to move them (noisy ones at test time). Range is judged on the
    same poses. With ``extent``, boxes centred outside it are dropped; a
    neighbour's boxes covering the ego's position (its detections of the ego) always are.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if len(predictions) != len(poses):
        raise ValueError(f"{len(predictions)} CAVs' predictions but {len(poses)} poses")
    boxes, scores = [], []
    for k, (b, s) in enumerate(predictions):
        if k and np.hypot(*(poses[k, :2] - poses[0, :2])) > comm_range:
            continue
        b, s = np.asarray(b, dtype=np.float64).reshape(-1, 7), np.asarray(s, dtype=np.float64).reshape(-1)
        if k:
            b = boxes_to_ego(b, poses[k], poses[0])
            seen_ego = covers_origin(b)
            b, s = b[~seen_ego], s[~seen_ego]
        boxes.append(b)
        scores.append(s)
    b, s = np.concatenate(boxes), np.concatenate(scores)
    if extent is not None:
        inside = boxes_in_extent(b, extent)
        b, s = b[inside], s[inside]
    if len(b) == 0:
        return b, s
    keep = rotated_nms(b, s, nms_iou, max_out=max_out)
    return b[keep], s[keep]
