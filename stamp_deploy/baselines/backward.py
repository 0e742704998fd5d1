"""HEAL-style backward alignment (Lu et al., ICLR 2024), the paper's strongest baseline.

A *base* collaborative model (here A1's: encoder, pyramid fusion, detection
head, trained with homogeneous collaboration) defines the feature space. A new
agent type joins by training only its encoder, plus the resizer onto the
base's grid (:class:`~stamp_deploy.baselines.shared.AlignedEncoder`), against
the base's **frozen** fusion layer and decoder. As in HEAL this needs only
the new agent's own data: every CAV of a training scene is a single-agent
sample (its feature alone through the base's fusion and decoder, its own
LiDAR visibility as ground truth), so no collaborative data and no other
agent's model is involved. At inference the aligned encoders' features are
fused by the base's fusion layer like the base's own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import torch

from ..models.train import TrainRecipe
from .shared import AlignedEncoder, model_digest, train_or_load

__all__ = ["individual_loss", "backward_identity", "train_backward"]


def individual_loss(base, features: torch.Tensor, batch) -> tuple[torch.Tensor, dict]:
    """Every CAV of ``batch`` alone through ``base``'s fusion layer and decoder, against what its own LiDAR sees."""
    n = features.shape[0]
    out = base.decode(base.fusion(features, torch.ones(n, dtype=torch.long)))
    scenes, egos, own = [], [], []
    for s in batch.scenes:
        for k in range(s.num_agents):
            scenes.append(s)
            egos.append(k)
            own.append([k])
    return base.head.loss(out, base.head.targets(scenes, egos, own))


def backward_identity(base, agent, agent_ref: str, recipe: TrainRecipe, data: dict) -> dict:
    """What a trained encoder depends on: the base's and the agent's weights, the recipe and the data."""
    return {
        "method": "backward",
        "agent": agent_ref,
        "agent_sha256": model_digest(agent),
        "base": getattr(base, "name", "base"),
        "base_sha256": model_digest(base),
        "recipe": recipe.to_dict(),
        "data": data,
    }


def train_backward(
    base,
    agent,
    agent_ref: str,
    scenes: Sequence,
    recipe: TrainRecipe,
    folder: str | Path,
    data: dict,
    progress: Callable[[int, dict], None] | None = None,
    stage: Callable | None = None,
    description: str | None = None,
    on_status: Callable[[str | None], None] | None = None,
) -> tuple[AlignedEncoder, dict]:
    """Align ``agent``'s encoder to ``base`` (frozen) on ``scenes``; resumable; writes ``folder``.

    Returns the trained encoder and its ``train.json``. A finished folder with
    the same identity is loaded instead of retrained. ``stage``, ``description``
    and ``on_status`` as in :func:`~stamp_deploy.baselines.shared.train_or_load`.
    """
    identity = backward_identity(base, agent, agent_ref, recipe, data)
    encoder = AlignedEncoder.of(agent, base.feature_spec)
    frozen = sum(p.numel() for p in base.fusion.parameters()) + sum(p.numel() for p in base.head.parameters())
    record = train_or_load(
        folder,
        encoder,
        identity,
        lambda batch, epoch: individual_loss(base, encoder(batch), batch),
        scenes,
        recipe,
        {"frozen_parameters": frozen},
        progress,
        stage,
        description or f"HEAL-style: align {agent_ref} to {getattr(base, 'name', 'base')}",
        frozen=(base,),
        on_status=on_status,
    )
    return encoder, record
