"""Training of collaborative agent models (homogeneous intermediate fusion).

Every CAV of a scene runs the same model, as the paper prepares its local
models. Adam with a step schedule; the data order of epoch e depends only on
(seed, e), so a run resumed from its checkpoint continues exactly as an
uninterrupted one would. Checkpoints are safetensors (weights and optimizer
moments) plus a small JSON of counters, written atomically after every epoch.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from safetensors.torch import load_file, save_file

from ..atomic import atomic_path, write_json
from ..world.loader import collate_scenes

__all__ = [
    "TrainRecipe",
    "train_model",
    "train_module",
    "run_epochs",
    "save_weights",
    "load_weights",
    "save_checkpoint",
    "load_checkpoint",
]


@dataclass(frozen=True)
class TrainRecipe:
    epochs: int = 12
    lr: float = 2e-3
    lr_step: int = 8  # epochs between learning-rate drops
    lr_gamma: float = 0.1
    batch_size: int = 2
    seed: int = 0
    weight_decay: float = 1e-4
    grad_clip: float = 10.0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.lr_step < 1:
            raise ValueError(f"invalid training recipe: {self}")

    def to_dict(self) -> dict:
        return asdict(self)


def save_weights(module: torch.nn.Module, path: str | Path, metadata: dict | None = None) -> Path:
    """Write a state dict as safetensors, atomically."""
    path = Path(path)
    tensors = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={k: str(v) for k, v in (metadata or {}).items()})
    return path


def load_weights(module: torch.nn.Module, path: str | Path) -> None:
    """Load safetensors weights; a missing or unexpected key is an error naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    state = load_file(str(path))
    result = module.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{path}: weights do not fit the model (missing {result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]})"
        )


def save_checkpoint(ckpt: Path, model, optimizer, state: dict) -> None:
    ckpt.mkdir(parents=True, exist_ok=True)
    save_weights(model, ckpt / "model.safetensors")
    opt_tensors = {}
    opt_state = optimizer.state_dict()
    for pid, st in opt_state["state"].items():
        for k, v in st.items():
            opt_tensors[f"{pid}.{k}"] = (
                v.detach().reshape(-1).clone() if v.dim() == 0 else v.detach().contiguous().clone()
            )
    with atomic_path(ckpt / "optimizer.safetensors") as tmp:
        save_file(opt_tensors, str(tmp))
    write_json(ckpt / "state.json", state)


def load_checkpoint(ckpt: Path, model, optimizer) -> dict | None:
    state_path = ckpt / "state.json"
    if not state_path.exists():
        return None
    state = json.loads(state_path.read_text())
    load_weights(model, ckpt / "model.safetensors")
    tensors = load_file(str(ckpt / "optimizer.safetensors"))
    opt_state = optimizer.state_dict()
    restored = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        restored.setdefault(int(pid), {})[name] = v.reshape(()) if name == "step" else v
    opt_state["state"] = restored
    optimizer.load_state_dict(opt_state)
    return state


def run_epochs(
    module,
    optimizer,
    ckpt: Path,
    state: dict,
    epochs: int,
    n: int,
    batch_size: int,
    seed: int,
    lr_at: Callable[[int], float],
    step: Callable[[list[int]], dict],
    progress=None,
    batches: Callable[[int, int, int, int], list[list[int]]] | None = None,
    save: Callable[[Path, dict], None] | None = None,
) -> dict:
    """The epoch loop shared by model training and adapter fitting (one process or one rank of many).

    Epoch e visits the ``n`` samples in an order drawn from (seed, e) alone, in
    batches of ``batch_size`` indices handed to ``step`` (which does the update
    and returns its losses); after every epoch the mean losses go into
    ``state["history"]`` and an atomic checkpoint is written, so a killed run
    resumes at the next epoch exactly as if it had not stopped.
    ``batches(n, batch_size, seed, epoch)`` replaces the batches (a rank's share
    of them), ``save(ckpt, state)`` the checkpoint writer.
    """
    for epoch in range(state["epoch"], epochs):
        lr = lr_at(epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr
        t0 = time.perf_counter()
        module.train()
        sums: dict[str, float] = {}
        steps = 0
        for idx in (batches or _shuffled_batches)(n, batch_size, seed, epoch):
            parts = step(idx)
            steps += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            if progress:
                progress(1, parts)
        state["history"].append({"epoch": epoch + 1, "lr": lr, **{k: v / max(steps, 1) for k, v in sums.items()}})
        state["wall_s"] += time.perf_counter() - t0
        state["epoch"] = epoch + 1
        if save is None:
            save_checkpoint(ckpt, module, optimizer, state)
        else:
            save(ckpt, state)
    return state


def _shuffled_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The ``n`` sample indices in an order drawn from (seed, epoch) alone, in batches of ``batch_size``."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1000 + epoch)).tolist()
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


def train_module(
    module: torch.nn.Module,
    loss_of: Callable[[object, int], tuple[torch.Tensor, dict]],
    scenes: Sequence,
    recipe: TrainRecipe,
    checkpoint_dir: str | Path,
    progress: Callable[[int, dict], None] | None = None,
) -> dict:
    """Train the parameters of ``module`` that require gradients against ``loss_of(batch, epoch)``; resumable.

    The loop behind :func:`train_model` and the paper's baselines
    (:mod:`stamp_deploy.baselines`): Adam with the recipe's step schedule and
    gradient clipping, batches of collated scenes, an atomic checkpoint of
    ``module`` after every epoch. Whatever ``loss_of`` uses outside ``module``
    (a frozen decoder) is neither updated nor checkpointed. Returns the state:
    per-epoch mean losses and the wall time of the epochs (this call plus any
    before an interruption).
    """
    ckpt = Path(checkpoint_dir)
    torch.manual_seed(recipe.seed)
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=recipe.lr, weight_decay=recipe.weight_decay)
    state = load_checkpoint(ckpt, module, optimizer) or {
        "epoch": 0,
        "history": [],
        "wall_s": 0.0,
        "recipe": recipe.to_dict(),
    }
    if state["recipe"] != recipe.to_dict():
        raise ValueError(f"{ckpt}: checkpoint was made with another recipe {state['recipe']}; use another folder")

    def step(idx: list[int]) -> dict[str, float]:
        batch = collate_scenes([scenes[j] for j in idx])
        total, parts = loss_of(batch, state["epoch"])
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, recipe.grad_clip)
        optimizer.step()
        return {"loss": float(total.detach()), **{k: float(v) for k, v in parts.items()}}

    lr_at = lambda epoch: recipe.lr * recipe.lr_gamma ** (epoch // recipe.lr_step)  # noqa: E731
    run_epochs(
        module,
        optimizer,
        ckpt,
        state,
        recipe.epochs,
        len(scenes),
        recipe.batch_size,
        recipe.seed,
        lr_at,
        step,
        progress,
    )
    module.eval()
    return state


def train_model(
    model: torch.nn.Module,
    scenes: Sequence,
    recipe: TrainRecipe,
    checkpoint_dir: str | Path,
    progress: Callable[[int, dict], None] | None = None,
) -> dict:
    """Train ``model`` (an AgentModel) with homogeneous collaboration; resumable.

    ``progress(steps_done, losses)`` is called after every step. Returns the
    history: per-epoch mean losses and the wall time spent in this call plus
    before any interruption.
    """
    return train_module(
        model, lambda batch, epoch: model.loss(model(batch), batch), scenes, recipe, checkpoint_dir, progress
    )
