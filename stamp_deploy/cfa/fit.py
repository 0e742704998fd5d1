"""Collaborative feature alignment (CFA): fit an agent's adapter/reverter pair.

With the agent's model (E_i, U_i, D_i) and the protocol model (E_P, U_P, D_P)
frozen, the pair is fitted on paired data (the same scenes seen by both
models) with the paper's losses:

* feature space (MSE): ``adapter(F_i)`` vs ``F_P``; ``reverter(F_P)`` vs ``F_i``;
  ``reverter(adapter(F_i).detach())`` vs ``F_i``;
* decision space: the protocol task loss of ``D_P(U_P(adapter(F_i)))`` (its
  gradient reaches only the adapter) and the local task loss of
  ``D_i(U_i(reverter(F_P)))`` plus ``D_i(U_i(reverter(adapter(F_i).detach())))``
  (gradient reaches only the reverter).

The encoders' outputs come from :class:`~stamp_deploy.cfa.cache.FeatureCache`.
Adam, lr 0.01 then x0.1 after the first epoch, 5 epochs by default. Each
epoch ends with an atomic checkpoint; a killed fit resumes where it stopped.

Under ``torchrun`` (:mod:`stamp_deploy.cfa.distributed`) the same fit runs
data-parallel: the pair's translations are one :class:`CFAForward` call
wrapped in DistributedDataParallel, every rank takes its share of the same
global batches, and rank 0 alone writes the checkpoint, ``pair.safetensors``
and ``fit.json``.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from ..models.agent import FeatureBatch
from ..models.train import load_checkpoint, save_checkpoint, save_weights
from .cache import FeatureCache
from .distributed import Ranks, run_epochs_distributed
from .record import FIT_JSON, FitRecord
from .translator import AdapterReverterPair

__all__ = ["LossWeights", "FitRecipe", "CFAForward", "fit_pair", "validate_pair", "parse_weights", "LOSS_MODES"]

LOSS_MODES = ("both", "feature", "decision")
REVERT_CONTEXTS = ("protocol", "ego")


@dataclass(frozen=True)
class LossWeights:
    feature_adapt: float = 0.5
    feature_revert: float = 0.5
    feature_cycle: float = 0.5
    decision_adapt: float = 0.5
    decision_revert: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            w = getattr(self, f.name)
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"loss weight {f.name} must be a finite number >= 0, got {w!r}")


def parse_weights(items: Sequence[str]) -> LossWeights:
    """``LossWeights`` from ``NAME=VALUE`` strings (``--weight``); the terms not named keep the paper's 0.5."""
    known = [f.name for f in fields(LossWeights)]
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise ValueError(f"--weight {item!r}: expected NAME=VALUE with NAME one of {', '.join(known)}")
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"--weight {item!r}: {value!r} is not a number") from None
    try:
        return LossWeights(**values)
    except ValueError as exc:
        raise ValueError(f"--weight: {exc}") from None


@dataclass(frozen=True)
class FitRecipe:
    epochs: int = 5
    lr: float = 0.01
    lr_drop: float = 0.1  # applied after the first epoch
    batch_size: int = 2
    seed: int = 0
    loss: str = "both"
    weights: LossWeights = field(default_factory=LossWeights)
    hidden: int = 64
    blocks: int = 3
    kind: str = "convnext"
    # Decision-space loss of the reverter: "protocol" fuses every CAV's reverted
    # protocol feature (the paper); "ego" lets the ego keep its own local feature
    # and reverts only the neighbours', as at deployment.
    revert_context: str = "protocol"

    def __post_init__(self) -> None:
        if self.loss not in LOSS_MODES:
            raise ValueError(f"--loss must be one of {', '.join(LOSS_MODES)}, got {self.loss!r}")
        if self.revert_context not in REVERT_CONTEXTS:
            raise ValueError(
                f"--revert-context must be one of {', '.join(REVERT_CONTEXTS)}, got {self.revert_context!r}"
            )
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError(f"invalid fit recipe: epochs {self.epochs}, batch_size {self.batch_size}, lr {self.lr}")

    def to_dict(self) -> dict:
        return asdict(self)


def _batch(scenes: Sequence, idx: list[int]) -> FeatureBatch:
    return FeatureBatch.of_scenes(scenes[i] for i in idx)


def freeze(model: nn.Module) -> nn.Module:
    """``model`` in eval mode with every parameter excluded from gradients (a frozen encoder, fusion layer, decoder)."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _with_own_ego(reverted: torch.Tensor, f_local: torch.Tensor, batch) -> torch.Tensor:
    """``reverted`` with each scene's ego row replaced by the ego's own local feature."""
    egos = torch.cumsum(batch.record_len, 0) - batch.record_len
    out = reverted.clone()
    out[egos] = f_local[egos]
    return out


class CFAForward(nn.Module):
    """The pair's three translations of one fitting step as a single module call
    (what DistributedDataParallel wraps: it syncs gradients of what its forward ran).

    Returns ``adapter(F_i)``, ``reverter(F_P)`` and ``reverter(adapter(F_i).detach())``.
    """

    def __init__(self, pair: AdapterReverterPair) -> None:
        super().__init__()
        self.pair = pair

    def forward(self, f_local: torch.Tensor, f_proto: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f_ip = self.pair.adapter(f_local)
        return f_ip, self.pair.reverter(f_proto), self.pair.reverter(f_ip.detach())


def _terms(
    pair, agent, protocol, f_local, f_proto, batch, loss_mode: str, revert_context: str = "protocol"
) -> dict[str, torch.Tensor]:
    """The loss terms of one step; ``pair`` is an AdapterReverterPair or a (wrapped) :class:`CFAForward`."""
    net = CFAForward(pair) if isinstance(pair, AdapterReverterPair) else pair
    f_ip, f_pi, f_ii = net(f_local, f_proto)
    if revert_context == "ego":
        ctx_pi, ctx_ii = _with_own_ego(f_pi, f_local, batch), _with_own_ego(f_ii, f_local, batch)
    else:
        ctx_pi, ctx_ii = f_pi, f_ii
    terms = {}
    if loss_mode in ("both", "feature"):
        terms["feature_adapt"] = F.mse_loss(f_ip, f_proto)
        terms["feature_revert"] = F.mse_loss(f_pi, f_local)
        terms["feature_cycle"] = F.mse_loss(f_ii, f_local)
    if loss_mode in ("both", "decision"):
        terms["decision_adapt"] = protocol.loss(protocol.decode(protocol.fuse(f_ip, batch)), batch)[0]
        terms["decision_revert"] = (
            agent.loss(agent.decode(agent.fuse(ctx_pi, batch)), batch)[0]
            + agent.loss(agent.decode(agent.fuse(ctx_ii, batch)), batch)[0]
        )
    return terms


@torch.no_grad()
def validate_pair(pair, agent, protocol, scenes, local: FeatureCache, proto: FeatureCache, batch_size: int = 4) -> dict:
    """fit.json's validation measures on held-out scenes."""
    pair.eval()
    device = next(pair.parameters()).device
    acc_p, acc_i = protocol.metric(), agent.metric()
    se_a = se_r = n_a = n_r = 0.0
    for i in range(0, len(local), batch_size):
        idx = list(range(i, min(len(local), i + batch_size)))
        batch = _batch(scenes, idx)
        f_local = torch.cat([local[j] for j in idx]).to(device)
        f_proto = torch.cat([proto[j] for j in idx]).to(device)
        f_ip, f_pi = pair.adapter(f_local), pair.reverter(f_proto)
        se_a += float(((f_ip - f_proto) ** 2).sum())
        n_a += f_proto.numel()
        se_r += float(((f_pi - f_local) ** 2).sum())
        n_r += f_local.numel()
        protocol.update_metric(acc_p, protocol.predict(protocol.decode(protocol.fuse(f_ip, batch))), batch)
        agent.update_metric(acc_i, agent.predict(agent.decode(agent.fuse(f_pi, batch))), batch)
    return {
        "scenes": len(local),
        "feature_mse_adapt": se_a / max(n_a, 1),
        "feature_mse_revert": se_r / max(n_r, 1),
        "protocol_metric_on_adapted": {protocol.main_metric: float(acc_p.compute()[protocol.main_metric])},
        "local_metric_on_reverted": {agent.main_metric: float(acc_i.compute()[agent.main_metric])},
    }


def _new_pair(agent, protocol, recipe: FitRecipe, ranks: Ranks) -> tuple[AdapterReverterPair, torch.optim.Optimizer]:
    """The recipe's pair, initialised from ``recipe.seed`` on this rank's device, and its optimizer."""
    torch.manual_seed(recipe.seed)
    pair = AdapterReverterPair(
        agent.feature_spec, protocol.feature_spec, hidden=recipe.hidden, blocks=recipe.blocks, kind=recipe.kind
    )
    # NHWC: the ConvNeXt blocks' depthwise and 1x1 convolutions train ~1.5x faster on CPU than in NCHW
    # (same values up to float rounding; saved weights are written contiguous, as always)
    pair.to(ranks.device, memory_format=torch.channels_last)
    return pair, torch.optim.Adam(pair.parameters(), lr=recipe.lr)


def _resume(ckpt: Path, pair: AdapterReverterPair, optimizer: torch.optim.Optimizer, recipe: FitRecipe) -> dict:
    """The state of an interrupted fit of the same recipe (pair and optimizer restored), or a fresh one."""
    state = load_checkpoint(ckpt, pair, optimizer) or {
        "epoch": 0,
        "history": [],
        "wall_s": 0.0,
        "recipe": recipe.to_dict(),
    }
    if state["recipe"] != json.loads(json.dumps(recipe.to_dict())):
        raise ValueError(f"{ckpt}: an interrupted fit with another recipe is there; remove it or use another --out")
    return state


def _step_fn(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    agent,
    protocol,
    train_scenes: Sequence,
    local: FeatureCache,
    proto: FeatureCache,
    recipe: FitRecipe,
    ranks: Ranks,
) -> Callable[[list[int]], dict[str, float]]:
    """One optimisation step on this rank's share of a global batch (all of it in one process)."""
    weights = asdict(recipe.weights)

    def step(idx: list[int]) -> dict[str, float]:
        batch = _batch(train_scenes, idx)
        f_local = torch.cat([local[j] for j in idx]).to(ranks.device)
        f_proto = torch.cat([proto[j] for j in idx]).to(ranks.device)
        terms = _terms(net, agent, protocol, f_local, f_proto, batch, recipe.loss, recipe.revert_context)
        # The feature terms are means over this rank's agents (scenes have 2-5); weighted by the rank's share
        # of the global batch's agents, DDP's gradient average is the gradient of the global batch's mean
        # (the share is exactly 1 in one process).
        share = ranks.world_size * batch.num_agents / ranks.sum([batch.num_agents])[0]
        terms = {k: v * share if k.startswith("feature") else v for k, v in terms.items()}
        total = sum(weights[k] * v for k, v in terms.items())
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        return ranks.mean({"loss": float(total.detach()), **{k: float(v.detach()) for k, v in terms.items()}})

    return step


def fit_pair(
    agent,
    protocol,
    train_scenes: Sequence,
    val_scenes: Sequence,
    caches: dict[str, FeatureCache],
    recipe: FitRecipe,
    out_dir: str | Path,
    identity: dict,
    progress: Callable[[int, dict], None] | None = None,
    ranks: Ranks | None = None,
) -> dict:
    """Fit and write ``pair.safetensors`` + ``fit.json`` into ``out_dir``; returns fit.json's content.

    ``caches`` holds built FeatureCaches: ``local_train``, ``protocol_train``,
    ``local_val``, ``protocol_val``. ``identity`` (agent and protocol names,
    digests, protocol id/version) is recorded in fit.json as is. With
    ``ranks`` of a torchrun job the fit is data-parallel (module docstring);
    every rank returns rank 0's fit.json content.
    """
    ranks = ranks or Ranks()
    out = Path(out_dir)
    if ranks.is_main:
        out.mkdir(parents=True, exist_ok=True)
    ckpt = out / ".checkpoint"
    freeze(agent)
    freeze(protocol)
    if ranks.device.type != "cpu":
        agent.to(ranks.device)
        protocol.to(ranks.device)
    pair, optimizer = _new_pair(agent, protocol, recipe, ranks)
    state = _resume(ckpt, pair, optimizer, recipe)
    local, proto = caches["local_train"], caches["protocol_train"]
    lr_at = lambda epoch: recipe.lr * (recipe.lr_drop if epoch >= 1 else 1.0)  # noqa: E731

    net = CFAForward(pair)
    if ranks.distributed:
        net = DistributedDataParallel(net, device_ids=[ranks.local_rank] if ranks.device.type == "cuda" else None)
    step = _step_fn(net, optimizer, agent, protocol, train_scenes, local, proto, recipe, ranks)
    run_epochs_distributed(
        net,
        optimizer,
        ckpt,
        state,
        recipe.epochs,
        len(local),
        recipe.batch_size,
        recipe.seed,
        lr_at,
        step,
        ranks,
        save=lambda c, s: save_checkpoint(c, pair, optimizer, s),
        progress=progress,
    )

    fit = None
    if ranks.is_main:
        fit = _finish(pair, agent, protocol, val_scenes, caches, recipe, out, identity, state, ranks)
    return ranks.broadcast(fit)


def _finish(
    pair, agent, protocol, val_scenes, caches, recipe, out: Path, identity: dict, state: dict, ranks: Ranks
) -> dict:
    """Validate and write the results (rank 0)."""
    local, proto = caches["local_train"], caches["protocol_train"]
    t_val = time.perf_counter()
    validation = validate_pair(pair, agent, protocol, val_scenes, caches["local_val"], caches["protocol_val"])
    counts = pair.num_parameters()
    fit = {
        "schema_version": 1,
        **identity,
        "pair": pair.config(),
        "num_parameters": counts,
        "recipe": recipe.to_dict(),
        "epochs": state["history"],
        "wall_s": {
            "fit": round(state["wall_s"], 2),
            "validation": round(time.perf_counter() - t_val, 2),
            "feature_cache_build": {k: round(c.build_seconds, 2) for k, c in caches.items()},
            # without the cache, every epoch would run both frozen encoders over the training scenes again
            "encoders_without_cache": round(recipe.epochs * (local.pass_seconds + proto.pass_seconds), 2),
        },
        "feature_cache": {k: c.describe() for k, c in caches.items()},
        "data_parallel": ranks.describe(),
        "validation": validation,
    }
    record = FitRecord.model_validate(fit)  # validated on write, before anything is written
    pair.cpu()
    save_weights(pair, out / "pair.safetensors")
    record.write(out / FIT_JSON)
    fit = record.to_dict()
    shutil.rmtree(out / ".checkpoint", ignore_errors=True)
    return fit
