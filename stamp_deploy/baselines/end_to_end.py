"""End-to-end training of every heterogeneous agent together (the paper's "E2E" baseline).

All ``N`` agents' encoders (each with its resizer onto the shared grid), one
fusion layer and one decoder are trained jointly with heterogeneous
collaboration: in every training scene each CAV runs one of the ``N``
encoders, assigned in a rotation that moves with the scene and the epoch, so
over ``N`` epochs every encoder sees every CAV position equally often. The
paper trains ``30 N`` epochs for ``N`` models (30 for one) "to ensure all
models receive the same amount of supervision"; the recipe here is the
single-model recipe with ``N`` times its epochs (and its learning-rate drop
moved proportionally).

The shared space is A1's FeatureSpec; training starts from the agents'
pretrained encoders and from A1's fusion layer and decoder (see
:mod:`.shared`). Adding an agent means training everything again.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import nn

from ..models.agent import AgentModel
from ..models.train import TrainRecipe
from .shared import AlignedEncoder, clone_module, encode_by_type, model_digest, train_or_load

__all__ = [
    "EndToEndModel",
    "end_to_end_identity",
    "end_to_end_recipe",
    "rotation_types",
    "train_end_to_end",
    "build_end_to_end",
]


def end_to_end_recipe(single: TrainRecipe, n: int) -> TrainRecipe:
    """``n`` times the single-model recipe's epochs, the learning-rate drop at the same fraction of training."""
    return replace(single, epochs=single.epochs * n, lr_step=max(1, single.lr_step * n))


def rotation_types(names: Sequence[str], scenes, epoch: int) -> list[str]:
    """Encoder of every CAV of a training batch: CAV k of a scene runs ``names[(k + scene_id + epoch) % N]``."""
    n = len(names)
    return [names[(k + s.scene_id + epoch) % n] for s in scenes for k in range(s.num_agents)]


class EndToEndModel(nn.Module):
    """``N`` encoders writing into one space, one fusion layer and one decoder (an AgentModel without encoder)."""

    def __init__(self, encoders: dict[str, nn.Module], collab: AgentModel):
        super().__init__()
        self.names = list(encoders)
        self.keys = {n: f"a{i}" for i, n in enumerate(self.names)}  # module names without dots
        self.encoders = nn.ModuleDict({self.keys[n]: e for n, e in encoders.items()})
        self.collab = collab
        self.feature_spec = collab.feature_spec

    def encoder(self, name: str) -> nn.Module:
        return self.encoders[self.keys[name]]

    def encode_types(self, batch, types: list[str]) -> torch.Tensor:
        return encode_by_type({n: self.encoder(n) for n in self.names}, batch, types)

    def loss_of(self, batch, epoch: int) -> tuple[torch.Tensor, dict]:
        feats = self.encode_types(batch, rotation_types(self.names, batch.scenes, epoch))
        return self.collab.loss(self.collab.decode(self.collab.fuse(feats, batch)), batch)


def build_end_to_end(names: Sequence[str], agents: dict) -> EndToEndModel:
    """Started from the agents' pretrained encoders and from A1's (``names[0]``) fusion layer and decoder."""
    base = agents[names[0]]
    shared = base.feature_spec
    encoders = {n: AlignedEncoder.of(agents[n], shared) for n in names}
    collab = AgentModel(
        "end-to-end",
        "mixed",
        base.task,
        shared,
        nn.Identity(),
        clone_module(base.fusion),
        clone_module(base.head),
        comm_range=base.comm_range,
    )
    model = EndToEndModel(encoders, collab)
    for p in model.parameters():
        p.requires_grad_(True)
    return model


def end_to_end_identity(names: Sequence[str], agents: dict, recipe: TrainRecipe, data: dict) -> dict:
    return {
        "method": "end-to-end",
        "agents": list(names),
        "agent_sha256": [model_digest(agents[n]) for n in names],
        "recipe": recipe.to_dict(),
        "data": data,
    }


def train_end_to_end(
    names: Sequence[str],
    agents: dict,
    scenes: Sequence,
    recipe: TrainRecipe,
    folder: str | Path,
    data: dict,
    progress: Callable[[int, dict], None] | None = None,
    stage: Callable | None = None,
    description: str | None = None,
    on_status: Callable[[str | None], None] | None = None,
) -> tuple[EndToEndModel, dict]:
    """Train (or load, when ``folder`` holds this very training) the joint model; ``recipe`` is already ``N``-scaled.

    ``stage``, ``description`` and ``on_status`` as in :func:`~stamp_deploy.baselines.shared.train_or_load`.
    """
    identity = end_to_end_identity(names, agents, recipe, data)
    model = build_end_to_end(names, agents)
    record = train_or_load(
        folder,
        model,
        identity,
        model.loss_of,
        scenes,
        recipe,
        None,
        progress,
        stage,
        description or f"end-to-end: {len(names)} agents, {recipe.epochs} epochs",
        on_status=on_status,
    )
    return model, record
