"""The paper's training-cost figure, measured: trained parameters and training wall time as agents join.

For ``n = 1..N`` heterogeneous agents (A1 first, then A2, A3, ... joining one
at a time) every method's *own* training code runs on the same few training
scenes, one after the other in the same run, each component (a model, an
encoder, a pair, a joint training) in a fresh process of its own with the
same CPU threads:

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

import multiprocessing
import os
import platform
import zlib
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import torch

from ..baselines.backward import train_backward
from ..baselines.end_to_end import train_end_to_end
from ..cfa.cache import FeatureCache, model_digest
from ..cfa.fit import FitRecipe, fit_pair
from ..cfa.job import fit_identity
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


def _model(name: str, arch: dict, role: str = ""):
    """The (untrained) model ``name``, the same weights in every process (its cache is found again by them)."""
    torch.manual_seed(zlib.crc32(f"{name}/{role}".encode()))
    return build_model(name, arch)


def _caches(work: Path, model, name: str, data_id: dict, scenes: Sequence, val_scenes: Sequence) -> dict:
    return {
        split: FeatureCache(work / "cache", model, name, data_id, split, len(s)).build(s)
        for split, s in (("train", scenes), ("val", val_scenes))
    }


def _component(task: dict) -> dict:
    """Train one method's component for ``cost.epochs_run`` epochs and return what it cost (run in a fresh process)."""
    torch.set_num_threads(task["threads"])
    archs, names, i, cost = task["archs"], list(task["archs"]), task["index"], task["cost"]
    scenes, val_scenes, work, data_id = task["scenes"], task["val_scenes"], Path(task["work"]), task["data_id"]
    a1 = names[0]
    protocol = _model(a1, archs[a1])
    if task["kind"] == "base":  # the protocol = HEAL's base, then the protocol's feature cache
        st = train_model(_model(a1, archs[a1], "base"), scenes, cost.run(), work / "base")
        cache = _caches(work, protocol, "protocol", data_id, scenes, val_scenes)["train"]
        return {
            "s_per_epoch": _per_epoch(st["wall_s"], cost),
            "protocol_feature_cache_s": cache.build_seconds,
            "parameters": sum(p.numel() for p in protocol.parameters()),
        }
    if task["kind"] == "heal":  # A(i+1)'s encoder against the frozen base
        _, rec = train_backward(
            protocol,
            _model(names[i], archs[names[i]]),
            names[i],
            scenes,
            cost.run(),
            work / "heal" / f"a{i + 1}",
            data_id,
        )
        return {"s_per_epoch": _per_epoch(rec["wall_s"], cost), "parameters": rec["trained_parameters"]}
    if task["kind"] == "stamp":  # A(i+1)'s feature cache and pair (A1's local model is distinct from the protocol)
        local = _model(names[i], archs[names[i]], "local" if i == 0 else "")
        own = _caches(work, local, f"a{i + 1}", data_id, scenes, val_scenes)
        proto = _caches(work, protocol, "protocol", data_id, scenes, val_scenes)  # built by "base": read from disk
        caches = {
            "local_train": own["train"],
            "protocol_train": proto["train"],
            "local_val": own["val"],
            "protocol_val": proto["val"],
        }
        fit_recipe = replace(cost.fit, epochs=cost.epochs_run, batch_size=cost.batch_size)
        fit = fit_pair(
            local,
            protocol,
            scenes,
            val_scenes,
            caches,
            fit_recipe,
            work / "stamp" / f"a{i + 1}",
            identity=fit_identity(
                names[i], local, model_digest(local), a1, {"id": f"bench-{a1}", "version": "bench"}, protocol, data_id
            ),
        )
        return {
            "feature_cache_s": own["train"].build_seconds,
            "s_per_epoch": _per_epoch(fit["wall_s"]["fit"], cost),
            "parameters": fit["num_parameters"]["total"],
        }
    if task["kind"] == "e2e":  # all of A1..A(i+1) together
        k = i + 1
        models = {n: _model(n, archs[n]) for n in names[:k]}
        _, rec = train_end_to_end(names[:k], models, scenes, cost.run(), work / "e2e" / f"n{k}", data_id)
        return {"s_per_epoch": _per_epoch(rec["wall_s"], cost), "parameters": rec["trained_parameters"]}
    raise ValueError(f"unknown cost component {task['kind']!r}")


def _isolated(task: dict) -> dict:
    """:func:`_component` in a fresh process of its own, so that no measurement inherits another's
    allocator, caches or memory (in one process a pair fit measured after the wide encoders' trainings
    ran up to 1.4x slower than the very same fit measured first)."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        try:
            return pool.submit(_measured_in_process, task).result()
        except (
            BrokenProcessPool
        ) as exc:  # killed (out of memory, a signal): say which measurement, not a pool's traceback
            raise ValueError(
                f"efficiency: the process measuring {task['kind']} of A{task['index'] + 1} "
                f"({list(task['archs'])[task['index']]}) died: {exc}"
            ) from None


def _measured_in_process(task: dict) -> dict:
    return {**_component(task), "process": os.getpid()}


def _run_components(
    names: list[str], archs: dict[str, dict], cost: CostRecipe, run: Callable, say: Callable[[str], None]
) -> tuple[dict[str, dict], dict[int, dict]]:
    """Each agent's HEAL-style encoder (not A1's), its STAMP cache + pair, and the end-to-end training as it
    joins, each in a fresh process; returns (per agent, end-to-end by agent count)."""
    agents: dict[str, dict] = {}
    e2e: dict[int, dict] = {}
    for i, n in enumerate(names):
        row: dict = {"architecture": archs[n]}
        if i > 0:  # HEAL: A1 is the base, the others align to it
            say(f"A{i + 1} {n}: HEAL-style encoder, {cost.epochs_run} epoch(s)")
            row["heal"] = run("heal", i)
        say(f"A{i + 1} {n}: STAMP feature cache + pair, {cost.epochs_run} epoch(s)")
        row["stamp"] = run("stamp", i)
        say(f"end-to-end with {i + 1} agent(s): {cost.epochs_run} epoch(s)")
        e2e[i + 1] = run("e2e", i)
        agents[n] = row
    return agents, e2e


def _recipe_seconds(names: list[str], agents: dict[str, dict], e2e: dict[int, dict], cost: CostRecipe) -> list[dict]:
    """Adds each component's recipe cost ``s`` (seconds per epoch x the recipe's epochs); returns each
    additional agent's HEAL-style and STAMP seconds."""
    per_agent = []
    for i, n in enumerate(names):
        r = agents[n]
        r["stamp"]["s"] = r["stamp"]["feature_cache_s"] + r["stamp"]["s_per_epoch"] * cost.pair_epochs
        if i:
            r["heal"]["s"] = r["heal"]["s_per_epoch"] * cost.model_epochs
            per_agent.append(
                {
                    "agent": n,
                    "index": i + 1,
                    "heal_s": r["heal"]["s"],
                    "stamp_s": r["stamp"]["s"],
                    "heal_over_stamp": r["heal"]["s"] / r["stamp"]["s"],
                }
            )
    for k, r in e2e.items():
        r["s"] = r["s_per_epoch"] * cost.model_epochs * k
    return per_agent


def _cost_curves(
    names: list[str],
    agents: dict[str, dict],
    e2e: dict[int, dict],
    base_s: float,
    stamp_once: float,
    protocol_params: int,
) -> dict:
    """Every method's cumulative seconds and trained parameters for ``n = 1..N`` agents."""
    curves = {m: {"seconds": [], "parameters": []} for m in METHOD_CURVES}
    curves["end-to-end"]["from_scratch_seconds"] = []
    for n in range(1, len(names) + 1):
        joined = names[1:n]
        curves["STAMP"]["seconds"].append(stamp_once + sum(agents[a]["stamp"]["s"] for a in joined))
        curves["STAMP"]["parameters"].append(protocol_params + sum(agents[a]["stamp"]["parameters"] for a in joined))
        curves["STAMP (separate protocol)"]["seconds"].append(
            stamp_once + sum(agents[a]["stamp"]["s"] for a in names[:n])
        )
        curves["STAMP (separate protocol)"]["parameters"].append(
            protocol_params + sum(agents[a]["stamp"]["parameters"] for a in names[:n])
        )
        curves["HEAL-style"]["seconds"].append(base_s + sum(agents[a]["heal"]["s"] for a in joined))
        curves["HEAL-style"]["parameters"].append(
            protocol_params + sum(agents[a]["heal"]["parameters"] for a in joined)
        )
        curves["end-to-end"]["seconds"].append(sum(e2e[k]["s"] for k in range(1, n + 1)))
        curves["end-to-end"]["from_scratch_seconds"].append(e2e[n]["s"])
        curves["end-to-end"]["parameters"].append(e2e[n]["parameters"])
    return curves


def _per_additional_agent(per_agent: list[dict]) -> dict:
    """The mean HEAL-style and STAMP seconds per additional agent, and their ratios."""
    heal_mean = sum(p["heal_s"] for p in per_agent) / len(per_agent)
    stamp_mean = sum(p["stamp_s"] for p in per_agent) / len(per_agent)
    return {
        "agents": per_agent,
        "heal_mean_s": heal_mean,
        "stamp_mean_s": stamp_mean,
        "heal_over_stamp_mean": heal_mean / stamp_mean,
        "heal_over_stamp_min": min(p["heal_over_stamp"] for p in per_agent),
        "stamp_at_most_a_seventh_of_heal": stamp_mean <= heal_mean / 7,
    }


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
    scenes = list(scenes)[: cost.scenes]
    val_scenes = list(val_scenes)[:1] or scenes[:1]
    data_id = dict(data_id or {}, bench="efficiency", scenes=len(scenes))
    load_before = _loadavg()
    common = {
        "archs": archs,
        "cost": cost,
        "scenes": scenes,
        "val_scenes": val_scenes,
        "work": str(Path(work)),
        "data_id": data_id,
        "threads": torch.get_num_threads(),
    }
    run = lambda kind, i=0: _isolated({**common, "kind": kind, "index": i})  # noqa: E731

    a1 = names[0]
    say(
        f"protocol / HEAL base {a1}: {cost.epochs_run} epoch(s) on {len(scenes)} scenes, then the protocol's feature cache"
    )
    base = run("base")
    base_epoch, proto_cache_s, protocol_params = (
        base["s_per_epoch"],
        base["protocol_feature_cache_s"],
        base["parameters"],
    )
    agents, e2e = _run_components(names, archs, cost, run, say)

    # recipes: seconds per epoch x the recipe's epochs
    base_s = base_epoch * cost.model_epochs
    stamp_once = base_s + proto_cache_s
    per_agent = _recipe_seconds(names, agents, e2e, cost)
    curves = _cost_curves(names, agents, e2e, base_s, stamp_once, protocol_params)
    per_additional = _per_additional_agent(per_agent)
    return {
        "agents": names,
        "cost_recipe": asdict(cost),
        "scenes": len(scenes),
        "machine": {
            "platform": f"{platform.machine()} {os.cpu_count()} cpu",
            "torch_threads": torch.get_num_threads(),
            "load_average_before": load_before,
            "load_average_after": _loadavg(),
        },
        "one_time": {
            "protocol_or_base_s_per_epoch": base_epoch,
            "protocol_or_base_s": base_s,
            "protocol_feature_cache_s": proto_cache_s,
            "protocol_parameters": protocol_params,
            "process": base["process"],
        },
        "per_agent": agents,
        "end_to_end": {str(k): v for k, v in e2e.items()},
        "curves": curves,
        "per_additional_agent": per_additional,
        "accounting": __doc__.split("\n\n", 1)[1].strip(),
    }


def efficiency_figure(result: dict):
    """Trained parameters and cumulative training time against the number of agents (the paper's figure), and
    each additional agent's HEAL-style / STAMP time ratio against the size of the encoder HEAL-style trains."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = list(range(1, len(result["agents"]) + 1))
    styles = {
        "STAMP": ("-", "o"),
        "STAMP (separate protocol)": (":", "o"),
        "HEAL-style": ("-", "s"),
        "end-to-end": ("-", "^"),
    }
    fig, (ax_p, ax_t, ax_r) = plt.subplots(1, 3, figsize=(15.5, 3.9))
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
    ax_t.set_title(
        f"per additional agent: HEAL-style {pa['heal_mean_s'] / 60:.1f} min, STAMP {pa['stamp_mean_s'] / 60:.1f} min "
        f"({pa['heal_over_stamp_mean']:.1f}x)",
        fontsize=9,
    )
    if "encoder_width" in result:
        ax_p.set_title(f"roster encoders at {result['encoder_width']}x the zoo's channel width", fontsize=9)
    ax_p.legend(fontsize=8)
    # agent by agent: the ratio grows with the encoder HEAL-style trains (the pair's size is fixed)
    rows = pa["agents"]
    enc = [result["per_agent"][p["agent"]]["heal"]["parameters"] / 1e6 for p in rows]
    ax_r.scatter(enc, [p["heal_over_stamp"] for p in rows], color="tab:green", zorder=3)
    for x, p in zip(enc, rows):
        ax_r.annotate(
            f"A{p['index']}", (x, p["heal_over_stamp"]), textcoords="offset points", xytext=(4, 3), fontsize=8
        )
    ax_r.axhline(7.2, color="0.4", ls="--", lw=1, label="paper: 7.2x on average")
    ax_r.axhline(
        pa["heal_over_stamp_mean"],
        color="tab:green",
        ls=":",
        lw=1,
        label=f"this run, on average: {pa['heal_over_stamp_mean']:.1f}x",
    )
    ax_r.set_xscale("log")
    ax_r.set_xlabel("parameters HEAL-style trains for the agent (M)")
    ax_r.set_ylabel("HEAL-style / STAMP time for the agent")
    ax_r.set_title("agent by agent (every pair has the paper's size)", fontsize=9)
    ax_r.grid(alpha=0.3)
    ax_r.legend(fontsize=8)
    fig.tight_layout()
    return fig
