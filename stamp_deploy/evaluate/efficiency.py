"""The paper's training-cost figure, measured: trained parameters and training wall time as agents join.

For ``n = 1..N`` heterogeneous agents (A1 first, then A2, A3, ... joining one
at a time) every method's *own* training code runs on the same few training
scenes, one CPU process, one after the other in the same run:

* **STAMP**: the protocol model once (A1's model is the protocol model here, so
  it is trained by the same recipe as HEAL's base: ``model_epochs`` epochs of
  homogeneous collaboration), plus the protocol's feature cache once; then per
  agent its own feature cache (one pass of its frozen encoder) and its pair fit
  (``pair_epochs`` epochs of :func:`~stamp_deploy.cfa.fit.fit_pair`). The
  ``STAMP (separate protocol)`` curve also charges a pair for A1, for a protocol
  that is nobody's local model. The local models themselves are the agents'
  own, trained before anyone collaborates: not charged (as in the paper).
* **HEAL-style**: the base model once (A1's, ``model_epochs``), then per agent
  the training of its encoder against the frozen base (``model_epochs``).
* **End-to-end**: when the n-th agent joins, all n encoders, the fusion layer
  and the decoder are trained again, ``model_epochs * n`` epochs; the
  cumulative curve sums those retrainings (``e2e_from_scratch_s`` is the last
  one alone).

Defaults are the paper's epochs (30 for every model, 30 N end-to-end, 5 for a
pair). Each component really trains ``epochs_run`` epochs over the scenes
through the same code as the accuracy comparison; its recipe's cost is the
measured seconds per epoch times the recipe's epochs (an epoch costs the same
whichever it is). Validation, checkpoint writing and model building are not
counted for anyone. Trained parameters: what each method's training updates
(STAMP: protocol + pairs; HEAL: base + aligned encoders; end-to-end: the
whole joint model at n).
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import torch

from ..baselines.backward import train_backward
from ..baselines.end_to_end import train_end_to_end
from ..cfa.cache import FeatureCache
from ..cfa.fit import FitRecipe, fit_pair
from ..models.train import TrainRecipe, train_model
from ..zoo.build import build_model

__all__ = ["CostRecipe", "measure_training_costs", "efficiency_figure", "METHOD_CURVES"]

METHOD_CURVES = ("STAMP", "STAMP (separate protocol)", "HEAL-style", "end-to-end")


@dataclass(frozen=True)
class CostRecipe:
    model_epochs: int = 30  # the paper: every local / protocol / base model and HEAL encoder
    pair_epochs: int = 5  # the paper: adapter + reverter
    scenes: int = 8  # training scenes every measurement runs on
    epochs_run: int = 1  # epochs really run per component
    batch_size: int = 2
    fit: FitRecipe = field(default_factory=FitRecipe)  # the pair's architecture and losses (its epochs are pair_epochs)

    def __post_init__(self) -> None:
        if min(self.model_epochs, self.pair_epochs, self.scenes, self.epochs_run, self.batch_size) < 1:
            raise ValueError(f"invalid cost recipe: {self}")

    def run(self) -> TrainRecipe:
        return TrainRecipe(epochs=self.epochs_run, lr_step=self.epochs_run + 1, batch_size=self.batch_size)


def _per_epoch(wall_s: float, cost: CostRecipe) -> float:
    return wall_s / cost.epochs_run


def _loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def measure_training_costs(
    archs: dict[str, dict],
    scenes: Sequence,
    val_scenes: Sequence,
    cost: CostRecipe = CostRecipe(),
    work: str | Path = "efficiency-work",
    data_id: dict | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Measure every method's training cost for the agents ``archs`` (A1 first) on ``scenes``; see the module docstring."""
    names = list(archs)
    if len(names) < 2:
        raise ValueError("the efficiency comparison needs at least two agents")
    say = progress or (lambda m: None)
    work = Path(work)
    scenes = list(scenes)[: cost.scenes]
    val_scenes = list(val_scenes)[:1] or scenes[:1]
    data_id = dict(data_id or {}, bench="efficiency", scenes=len(scenes))
    load_before = _loadavg()
    torch.manual_seed(0)
    models = {n: build_model(n, a) for n, a in archs.items()}
    a1 = names[0]
    separate_a1 = build_model(a1, archs[a1])  # A1 as a local model distinct from the protocol (same architecture)
    protocol = models[a1]
    fit_recipe = replace(cost.fit, epochs=cost.epochs_run, batch_size=cost.batch_size)

    say(f"protocol / HEAL base {a1}: {cost.epochs_run} epoch(s) on {len(scenes)} scenes")
    st = train_model(build_model(a1, archs[a1]), scenes, cost.run(), work / "base")
    base_epoch = _per_epoch(st["wall_s"], cost)
    protocol_params = sum(p.numel() for p in protocol.parameters())
    t0 = time.perf_counter()
    proto_caches = {split: FeatureCache(work / "cache", protocol, "protocol", data_id, split, len(s)).build(s)
                    for split, s in (("train", scenes), ("val", val_scenes))}
    proto_cache_s = proto_caches["train"].build_seconds
    say(f"protocol feature cache: {time.perf_counter() - t0:.1f} s")

    agents: dict[str, dict] = {}
    e2e: dict[int, dict] = {}
    for i, n in enumerate(names):
        row: dict = {"architecture": archs[n]}
        local = separate_a1 if i == 0 else models[n]
        if i > 0:  # HEAL: A1 is the base, the others align to it
            say(f"A{i + 1} {n}: HEAL-style encoder, {cost.epochs_run} epoch(s)")
            _, rec = train_backward(protocol, models[n], n, scenes, cost.run(), work / "heal" / f"a{i + 1}", data_id)
            row["heal"] = {"s_per_epoch": _per_epoch(rec["wall_s"], cost), "parameters": rec["trained_parameters"]}
        say(f"A{i + 1} {n}: STAMP feature cache + pair, {cost.epochs_run} epoch(s)")
        own = {split: FeatureCache(work / "cache", local, f"a{i + 1}", data_id, split, len(s)).build(s)
               for split, s in (("train", scenes), ("val", val_scenes))}
        caches = {"local_train": own["train"], "protocol_train": proto_caches["train"], "local_val": own["val"],
                  "protocol_val": proto_caches["val"]}
        fit = fit_pair(local, protocol, scenes, val_scenes, caches, fit_recipe, work / "stamp" / f"a{i + 1}", identity={})
        row["stamp"] = {"feature_cache_s": caches["local_train"].build_seconds, "s_per_epoch": _per_epoch(fit["wall_s"]["fit"], cost),
                        "parameters": fit["num_parameters"]["total"]}
        k = i + 1
        say(f"end-to-end with {k} agent(s): {cost.epochs_run} epoch(s)")
        _, rec = train_end_to_end(names[:k], models, scenes, cost.run(), work / "e2e" / f"n{k}", data_id)
        e2e[k] = {"s_per_epoch": _per_epoch(rec["wall_s"], cost), "parameters": rec["trained_parameters"]}
        agents[n] = row

    # recipes: seconds per epoch x the recipe's epochs
    base_s = base_epoch * cost.model_epochs
    stamp_once = base_s + proto_cache_s
    per_agent = []
    for i, n in enumerate(names):
        r = agents[n]
        r["stamp"]["s"] = r["stamp"]["feature_cache_s"] + r["stamp"]["s_per_epoch"] * cost.pair_epochs
        if i:
            r["heal"]["s"] = r["heal"]["s_per_epoch"] * cost.model_epochs
            per_agent.append({"agent": n, "index": i + 1, "heal_s": r["heal"]["s"], "stamp_s": r["stamp"]["s"],
                              "heal_over_stamp": r["heal"]["s"] / r["stamp"]["s"]})
    for k, r in e2e.items():
        r["s"] = r["s_per_epoch"] * cost.model_epochs * k

    curves = {m: {"seconds": [], "parameters": []} for m in METHOD_CURVES}
    curves["end-to-end"]["from_scratch_seconds"] = []
    for n in range(1, len(names) + 1):
        joined = names[1:n]
        curves["STAMP"]["seconds"].append(stamp_once + sum(agents[a]["stamp"]["s"] for a in joined))
        curves["STAMP"]["parameters"].append(protocol_params + sum(agents[a]["stamp"]["parameters"] for a in joined))
        curves["STAMP (separate protocol)"]["seconds"].append(stamp_once + sum(agents[a]["stamp"]["s"] for a in names[:n]))
        curves["STAMP (separate protocol)"]["parameters"].append(protocol_params + sum(agents[a]["stamp"]["parameters"] for a in names[:n]))
        curves["HEAL-style"]["seconds"].append(base_s + sum(agents[a]["heal"]["s"] for a in joined))
        curves["HEAL-style"]["parameters"].append(protocol_params + sum(agents[a]["heal"]["parameters"] for a in joined))
        curves["end-to-end"]["seconds"].append(sum(e2e[k]["s"] for k in range(1, n + 1)))
        curves["end-to-end"]["from_scratch_seconds"].append(e2e[n]["s"])
        curves["end-to-end"]["parameters"].append(e2e[n]["parameters"])
    heal_mean = sum(p["heal_s"] for p in per_agent) / len(per_agent)
    stamp_mean = sum(p["stamp_s"] for p in per_agent) / len(per_agent)
    return {
        "agents": names,
        "cost_recipe": asdict(cost),
        "scenes": len(scenes),
        "machine": {"platform": f"{platform.machine()} {os.cpu_count()} cpu", "torch_threads": torch.get_num_threads(),
                    "load_average_before": load_before, "load_average_after": _loadavg()},
        "one_time": {"protocol_or_base_s_per_epoch": base_epoch, "protocol_or_base_s": base_s, "protocol_feature_cache_s": proto_cache_s,
                     "protocol_parameters": protocol_params},
        "per_agent": agents,
        "end_to_end": {str(k): v for k, v in e2e.items()},
        "curves": curves,
        "per_additional_agent": {"agents": per_agent, "heal_mean_s": heal_mean, "stamp_mean_s": stamp_mean,
                                 "heal_over_stamp_mean": heal_mean / stamp_mean,
                                 "heal_over_stamp_min": min(p["heal_over_stamp"] for p in per_agent),
                                 "stamp_at_most_a_seventh_of_heal": stamp_mean <= heal_mean / 7},
        "accounting": __doc__.split("\n\n", 1)[1].strip(),
    }


def efficiency_figure(result: dict):
    """Trained parameters and cumulative training time against the number of agents (the paper's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = list(range(1, len(result["agents"]) + 1))
    styles = {"STAMP": ("-", "o"), "STAMP (separate protocol)": (":", "o"), "HEAL-style": ("-", "s"), "end-to-end": ("-", "^")}
    fig, (ax_p, ax_t) = plt.subplots(1, 2, figsize=(10.5, 3.9))
    for m, c in result["curves"].items():
        ls, mk = styles[m]
        ax_p.plot(n, [p / 1e6 for p in c["parameters"]], ls, marker=mk, label=m)
        ax_t.plot(n, [s / 60 for s in c["seconds"]], ls, marker=mk, label=m)
    ax_p.set_ylabel("trained parameters (M)")
    ax_t.set_ylabel(f"training wall time (min, {result['scenes']} scenes, cumulative)")
    for ax in (ax_p, ax_t):
        ax.set_xlabel("heterogeneous agents")
        ax.set_xticks(n)
        ax.grid(alpha=0.3)
    pa = result["per_additional_agent"]
    ax_t.set_title(f"per additional agent: HEAL-style {pa['heal_mean_s'] / 60:.1f} min, STAMP {pa['stamp_mean_s'] / 60:.1f} min "
                   f"({pa['heal_over_stamp_mean']:.1f}x)", fontsize=9)
    if "encoder_width" in result:
        ax_p.set_title(f"roster encoders at {result['encoder_width']}x the zoo's channel width", fontsize=9)
    ax_p.legend(fontsize=8)
    fig.tight_layout()
    return fig
