"""What the intermediate-fusion baselines share: one feature space and encoders that write into it.

HEAL-style backward alignment and end-to-end training both make every agent
produce features in *one* space (the base model's FeatureSpec) that one fusion
layer and one decoder read. An agent's own encoder keeps its architecture and
native grid; a resizer (HEAL's per-modality aligner: bilinear resize onto the
shared grid and a 1x1 conv onto its channels, the ``conv1x1``
:class:`~stamp_deploy.cfa.translator.FeatureTranslator`) brings its output
there. Both start from the agents' pretrained encoders, the same local models
STAMP aligns (HEAL uses pretrained backbones the same way).

A trained baseline is a folder: ``weights.safetensors`` plus ``train.json``
(what it is, the digests of the models it started from, the recipe, the
per-epoch losses and the wall time). :func:`trained_status` says whether a
folder still matches what would be trained now.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
from contextlib import nullcontext
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import nn

from ..atomic import write_json
from ..cfa.cache import model_digest
from ..cfa.fit import freeze
from ..cfa.translator import FeatureTranslator
from ..models.agent import select_agents
from ..models.train import TrainRecipe, load_weights, save_weights, train_module
from ..spec import FeatureSpec

__all__ = [
    "AlignedEncoder",
    "clone_module",
    "encode_by_type",
    "freeze",
    "num_trainable",
    "save_trained",
    "load_trained",
    "trained_status",
    "checkpoint_dir",
    "train_or_load",
    "no_stage",
    "model_digest",
]


def no_stage(description: str, total: int):
    """The progress-bar factory that shows nothing: its ``advance(n=1, info=None)`` does nothing."""
    return nullcontext(lambda n=1, info=None: None)


class AlignedEncoder(nn.Module):
    """An agent's encoder followed by a resizer onto the shared FeatureSpec (identity when the specs are equal)."""

    def __init__(self, encoder: nn.Module, native: FeatureSpec, shared: FeatureSpec):
        super().__init__()
        self.encoder = encoder
        self.native, self.feature_spec = native, shared
        self.resizer = nn.Identity() if native == shared else FeatureTranslator(native, shared, kind="conv1x1")

    @classmethod
    def of(cls, agent, shared: FeatureSpec) -> "AlignedEncoder":
        """Started from ``agent``'s pretrained encoder (a copy: the agent's model is left as it is)."""
        out = cls(clone_module(agent.encoder), agent.feature_spec, shared)
        for p in out.parameters():  # the agent's model may be frozen (for STAMP); this copy is trained
            p.requires_grad_(True)
        return out

    def forward(self, batch) -> torch.Tensor:
        return self.resizer(self.encoder(batch))


def clone_module(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` with fresh parameters; tensors it keeps from its last forward (a pyramid
    fusion's occupancy logits, which ``deepcopy`` refuses while they hold a graph) are detached first."""
    for sub in module.modules():
        for key, value in vars(sub).items():
            if isinstance(value, list) and value and all(isinstance(t, torch.Tensor) for t in value):
                setattr(sub, key, [t.detach() for t in value])
    return copy.deepcopy(module)


def encode_by_type(encoders, batch, types: list[str]) -> torch.Tensor:
    """(A, C, H, W): CAV k of ``batch`` encoded by ``encoders[types[k]]`` only (one sub-batch per type)."""
    if len(types) != batch.num_agents:
        raise ValueError(f"{len(types)} agent types for a batch of {batch.num_agents} agents")
    out = None
    for name in dict.fromkeys(types):
        keep = [k for k, t in enumerate(types) if t == name]
        f = encoders[name](select_agents(batch, keep))
        if out is None:
            out = f.new_zeros((len(types), *f.shape[1:]))
        out = out.index_copy(0, torch.tensor(keep), f)
    return out


def num_trainable(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def save_trained(folder: str | Path, module: nn.Module, record: dict) -> dict:
    """Write ``weights.safetensors`` and ``train.json`` (atomically, weights first)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    save_weights(module, d / "weights.safetensors")
    write_json(d / "train.json", record)
    return record


def load_trained(folder: str | Path, module: nn.Module) -> dict:
    """Load ``weights.safetensors`` into ``module`` (built as when it was trained); returns ``train.json``."""
    d = Path(folder)
    record = json.loads((d / "train.json").read_text())
    load_weights(module, d / "weights.safetensors")
    module.eval()
    return record


def trained_status(folder: str | Path, identity: dict) -> str | None:
    """None when ``folder`` holds a finished training whose identity (sources, recipe, data) is ``identity``;
    else why it must be (re)trained."""
    d = Path(folder)
    if not (d / "train.json").exists() or not (d / "weights.safetensors").exists():
        return (
            "not trained yet" if not (checkpoint_dir(d, identity) / "state.json").exists() else "interrupted: resuming"
        )
    try:
        record = json.loads((d / "train.json").read_text())
    except json.JSONDecodeError:
        return "unreadable train.json: retraining"
    if record.get("identity") != json.loads(json.dumps(identity)):
        return "trained from other models, recipe or data: retraining"
    return None


def checkpoint_dir(folder: str | Path, identity: dict) -> Path:
    """Where the training of ``identity`` into ``folder`` keeps its checkpoint until it is finished."""
    return (
        Path(folder) / f".checkpoint-{hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:10]}"
    )


def train_or_load(
    folder: str | Path,
    module: nn.Module,
    identity: dict,
    loss_of: Callable[[object, int], tuple[torch.Tensor, dict]],
    scenes: Sequence,
    recipe: TrainRecipe,
    record: dict | None = None,
    progress: Callable[[int, dict], None] | None = None,
    stage: Callable | None = None,
    description: str = "training",
    frozen: Sequence[nn.Module] = (),
    on_status: Callable[[str | None], None] | None = None,
) -> dict:
    """Load ``module`` from ``folder`` when it holds this very training (``identity``), else train and save it; resumable.

    ``on_status`` hears :func:`trained_status`'s verdict first. Training freezes
    ``frozen`` (what ``loss_of`` reads but must not update), trains ``module``
    with :func:`~stamp_deploy.models.train.train_module` in the identity's
    checkpoint folder under a ``stage(description, total)`` progress bar
    (:func:`~stamp_deploy.cfa.job.fit_adapter`'s factory), writes
    ``weights.safetensors`` and ``train.json`` (``record``'s entries after the
    trained parameters) and removes the checkpoint. Returns ``train.json``.
    """
    folder = Path(folder)
    why = trained_status(folder, identity)
    if on_status is not None:
        on_status(why)
    if why is None:
        return load_trained(folder, module)
    for m in frozen:
        freeze(m)
    ckpt = checkpoint_dir(folder, identity)
    steps = recipe.epochs * -(-len(scenes) // recipe.batch_size)
    with (stage or no_stage)(description, steps) as advance:

        def step_done(k: int, parts: dict) -> None:
            advance(k, f"loss {parts['loss']:.3f}")
            if progress is not None:
                progress(k, parts)

        state = train_module(module, loss_of, scenes, recipe, ckpt, step_done)
    out = {
        "schema_version": 1,
        "identity": identity,
        "trained_parameters": num_trainable(module),
        **(record or {}),
        "wall_s": round(state["wall_s"], 2),
        "epochs": state["history"],
    }
    save_trained(folder, module, out)
    shutil.rmtree(ckpt, ignore_errors=True)
    return out
