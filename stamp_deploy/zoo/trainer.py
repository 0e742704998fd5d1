"""``stamp zoo train``: definition -> trained weights -> card with measured metrics."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
from pathlib import Path
from typing import Callable

import torch

from ..atomic import sha256_file, write_json
from ..models.runner import evaluate_model
from ..models.train import TrainRecipe, save_weights, train_model
from ..version import __version__
from ..world.dataset import SceneShards
from .build import build_model, spec_of
from .definitions import DEFINITIONS
from .registry import CARD_SCHEMA_VERSION, ModelCard, ZooError

__all__ = ["ZOO_RECIPE", "NOISE_LEVELS", "architecture_of", "train_entry", "measure"]

# One recipe for the whole zoo, sized so that every entry trains in minutes on 2 CPU cores.
ZOO_RECIPE = TrainRecipe(epochs=10, lr=2e-3, lr_step=7, lr_gamma=0.1, batch_size=2, seed=0)
NOISE_LEVELS = (0.0, 0.2, 0.4)


def architecture_of(name: str) -> dict:
    if name not in DEFINITIONS:
        raise ZooError(f"no zoo definition named {name!r} (known: {', '.join(DEFINITIONS)})")
    d = dict(DEFINITIONS[name])
    d["feature_spec"] = spec_of(d).to_dict()
    return {k: d[k] for k in ("modality", "task", "feature_spec", "encoder", "fusion", "head")}


def measure(model, scenes, progress: Callable[[int], None] | None = None, seed: int = 0) -> dict:
    """The card's metrics: non-collaborative and homogeneous-collaborative at every noise level."""
    out = {"main_metric": model.main_metric, "noncollab": {}, "collab": {}}
    out["noncollab"]["sigma=0.0"] = evaluate_model(model, scenes, collaborate=False, progress=progress)
    for sigma in NOISE_LEVELS:
        out["collab"][f"sigma={sigma}"] = evaluate_model(
            model, scenes, collaborate=True, sigma=sigma, seed=seed, progress=progress
        )
    return out


def _data_identity(dataset: Path, n_train: int, n_test: int) -> dict:
    """The world and samples an entry is trained and measured on, as its card records them."""
    world = json.loads((Path(dataset) / "world.json").read_text())
    return {
        "world_digest": world["digest"],
        "dataset_seed": world["seed"],
        "train_split": "train",
        "train_samples": n_train,
        "test_split": "test",
        "test_samples": n_test,
    }


def _publish_weights(model, zoo_out: Path, name: str) -> tuple[Path, str]:
    """Write the weights atomically as ``zoo_out/NAME-DIGEST8.safetensors``; returns (path, sha256)."""
    zoo_out.mkdir(parents=True, exist_ok=True)
    staged = save_weights(model, zoo_out / f".staged-{name}.safetensors", {"name": name})
    digest = sha256_file(staged)
    weights = zoo_out / f"{name}-{digest[:8]}.safetensors"
    os.replace(staged, weights)
    return weights, digest


def _entry_card(
    name: str,
    arch: dict,
    model,
    weights: Path,
    digest: str,
    recipe: TrainRecipe,
    data: dict,
    state: dict,
    metrics: dict,
    reproduce: str | None,
) -> ModelCard:
    """The card of a trained entry: its definition, weights, recipe, training record and measured metrics."""
    definition = DEFINITIONS[name]
    return ModelCard(
        name=name,
        kind=definition["kind"],
        modality=definition["modality"],
        task=definition["task"],
        description=definition["description"],
        architecture=arch,
        feature_spec=model.feature_spec,
        weights=weights.name,
        sha256=digest,
        file_size=weights.stat().st_size,
        num_params=sum(p.numel() for p in model.parameters()),
        recipe={**recipe.to_dict(), "data": data, "homogeneous_collaboration": True},
        training={
            "wall_s": round(state["wall_s"], 1),
            "epochs": state["epoch"],
            "history": state["history"],
            "machine": f"{platform.machine()} {os.cpu_count()} cpu",
            "torch": torch.__version__,
            "stamp": __version__,
        },
        metrics={"split": "test", **metrics},
        reproduce=reproduce or f"stamp zoo train {name}",
        protocol={**definition["protocol"], "weights_sha256": digest} if definition["kind"] == "protocol" else None,
        schema_version=CARD_SCHEMA_VERSION,
    )


def _remove_earlier_weights(zoo_out: Path, name: str, weights: Path) -> None:
    for old in zoo_out.glob(f"{name}-*.safetensors"):  # earlier weights of this entry
        if old != weights and re.fullmatch(re.escape(name) + r"-[0-9a-f]{8}\.safetensors", old.name):
            old.unlink()


def train_entry(
    name: str,
    dataset: Path,
    zoo_out: Path,
    work_dir: Path,
    recipe: TrainRecipe = ZOO_RECIPE,
    train_samples: int | None = None,
    test_samples: int | None = None,
    on_step: Callable[[int, dict], None] | None = None,
    on_eval: Callable[[int], None] | None = None,
    reproduce: str | None = None,
) -> ModelCard:
    """Train zoo entry ``name`` on ``dataset`` and publish weights + card in ``zoo_out``.

    Training checkpoints go to ``work_dir`` (a rerun resumes); the weights and
    card appear in ``zoo_out`` only once everything, evaluation included, is done.
    ``reproduce`` is the command line the card records (default: the plain one).
    """
    arch = architecture_of(name)
    train_all, test_all = SceneShards(dataset, "train"), SceneShards(dataset, "test")
    n_train = len(train_all) if train_samples is None else min(train_samples, len(train_all))
    n_test = len(test_all) if test_samples is None else min(test_samples, len(test_all))
    if n_train == 0 or n_test == 0:
        raise ZooError(f"{dataset}: need training and test samples (have {len(train_all)} and {len(test_all)})")
    data = _data_identity(dataset, n_train, n_test)
    key = hashlib.sha256(json.dumps([arch, recipe.to_dict(), data], sort_keys=True).encode()).hexdigest()[:10]
    ckpt = Path(work_dir) / f"{name}-{key}"

    torch.manual_seed(recipe.seed)
    model = build_model(name, arch)
    train_scenes = train_all[:n_train]
    state = train_model(model, train_scenes, recipe, ckpt, progress=on_step)
    metrics = measure(model, test_all[:n_test], progress=on_eval)

    zoo_out = Path(zoo_out)
    weights, digest = _publish_weights(model, zoo_out, name)
    card = _entry_card(name, arch, model, weights, digest, recipe, data, state, metrics, reproduce)
    card_path = zoo_out / f"{name}.json"
    write_json(card_path, card.to_dict())
    _remove_earlier_weights(zoo_out, name, weights)
    card.path = card_path
    return card
