"""Fitting a fleet: many (agent, protocol) pairs from one plan file, resumable.

``stamp fit-adapter --plan PLAN`` fits the plan's pairs in order and skips
every pair whose fit folder already holds a finished, valid fit for the same
weights, recipe and data (:func:`~stamp_deploy.cfa.job.fit_status`), so an
interrupted fleet job resumes where it stopped: finished pairs are not fitted
again, the pair that was running continues from its last epoch's checkpoint.
Pairs that share an agent (or a protocol) and data share its feature caches.

Plan file, JSON (or TOML when the name ends in ``.toml``)::

    {"defaults": {"protocol": "protocol", "train_samples": 100, "val_samples": 50,
                  "recipe": {"epochs": 5}},
     "pairs": [
        {"agent": "agent1-lidar-voxel-attn-det"},
        {"agent": "agent2-camera-lss-pyramid-det", "loss": "feature"},
        {"agent": "mypkg.models:build", "out": "fits/mine", "recipe": {"epochs": 3, "lr": 0.005}}
     ]}

Pair keys (``defaults`` takes the same ones but ``agent`` and ``out``):
``agent`` (required: zoo name or ``package.module:factory``), ``protocol``,
``loss``, ``out`` (relative to the plan file; default
``exports/fits/PROTOCOL[-VARIANT...]/AGENT`` as for one fit), ``recipe``
(fields of :class:`~stamp_deploy.cfa.fit.FitRecipe`: epochs, lr, lr_drop,
batch_size, seed, hidden, blocks, kind, revert_context, weights),
``train_samples``, ``val_samples``, ``opv2v`` (an OPV2V folder, relative to
the plan file). What a pair does not set comes from ``defaults``, then from
the command line's options.

Shipped plans: a plan given by name (``stamp fit-adapter --plan table3``) is
read from the zoo's ``plans/`` folder (:func:`shipped_plans`); its relative
paths are relative to the current folder, as a single fit's default ``out``
is. ``table3`` fits the heterogeneous table's four pairs with the recipe the
project deploys (:func:`deployed_recipes`, which ``stamp demo`` uses too).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable, Mapping

from ..zoo.registry import zoo_dir
from ..zoo.resolve import resolve_agent
from .distributed import Ranks
from .fit import FitRecipe, LossWeights
from .job import default_fit_dir, fit_adapter, fit_status, load_protocol
from .paired_data import data_identity

__all__ = [
    "PlannedPair",
    "load_plan",
    "fit_plan",
    "shipped_plans",
    "deployed_recipes",
    "PAIR_KEYS",
    "RECIPE_KEYS",
    "DEPLOYED_PLAN",
]

PAIR_KEYS = ("agent", "protocol", "loss", "out", "recipe", "train_samples", "val_samples", "opv2v")
RECIPE_KEYS = tuple(f.name for f in fields(FitRecipe) if f.name != "loss")
_INT_FIELDS = {"epochs", "batch_size", "seed", "hidden", "blocks"}
_FLOAT_FIELDS = {"lr", "lr_drop"}
DEPLOYED_PLAN = "table3"  # the shipped plan of the heterogeneous setting's pairs, as the project deploys them


@dataclass(frozen=True)
class PlannedPair:
    agent: str
    protocol: str
    out: Path
    recipe: FitRecipe
    train_samples: int
    val_samples: int
    opv2v: Path | None = None

    @property
    def label(self) -> str:
        variant = [
            v
            for v in (
                self.recipe.loss if self.recipe.loss != "both" else "",
                self.recipe.kind if self.recipe.kind != "convnext" else "",
            )
            if v
        ]
        return f"{self.agent} -> {self.protocol}" + (f" ({', '.join(variant)})" if variant else "")


def shipped_plans() -> dict[str, Path]:
    """The plans shipped in the zoo (``plans/NAME.json``), by name."""
    return {p.stem: p for p in sorted((zoo_dir() / "plans").glob("*.json"))}


def _locate(ref: str | Path) -> tuple[Path, Path]:
    """(plan file, folder its relative paths start from): a file, else a shipped plan's name."""
    path = Path(ref)
    if path.is_file() or path.suffix or len(path.parts) > 1:
        return path, path.parent
    shipped = shipped_plans()
    if str(ref) in shipped:
        return shipped[str(ref)], Path.cwd()
    raise FileNotFoundError(f"{ref}: no such plan file, nor a shipped plan ({', '.join(shipped) or 'none shipped'})")


def _read(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no such plan file (shipped plans, by name: {', '.join(shipped_plans()) or 'none'})"
        ) from None
    if path.suffix == ".toml":
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            raise ValueError(f"{path}: TOML plans need Python 3.11 or later; write the plan as JSON") from None
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: malformed TOML plan ({exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: malformed JSON plan ({exc})") from None


def _recipe(where: str, values: Mapping) -> FitRecipe:
    kw = dict(values)
    for k, v in kw.items():
        if k in _INT_FIELDS and (isinstance(v, bool) or not isinstance(v, int)):
            raise ValueError(f"{where}: recipe {k} must be an integer, got {v!r}")
        if k in _FLOAT_FIELDS and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValueError(f"{where}: recipe {k} must be a number, got {v!r}")
    if "weights" in kw:
        w = kw["weights"]
        known = [f.name for f in fields(LossWeights)]
        if (
            not isinstance(w, dict)
            or any(k not in known for k in w)
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in w.values())
        ):
            raise ValueError(f"{where}: recipe weights must map some of {', '.join(known)} to numbers, got {w!r}")
        kw["weights"] = LossWeights(**w)
    try:
        return FitRecipe(**kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def _entry(where: str, raw, allowed: tuple[str, ...]) -> dict:
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected an object, got {type(raw).__name__}")
    unknown = [k for k in raw if k not in allowed]
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; known: {', '.join(allowed)}")
    recipe = raw.get("recipe", {})
    if not isinstance(recipe, dict) or any(k not in RECIPE_KEYS for k in recipe):
        bad = list(recipe) if isinstance(recipe, dict) else recipe
        raise ValueError(f"{where}: recipe must be an object with some of {', '.join(RECIPE_KEYS)}; got {bad!r}")
    for k in ("agent", "protocol", "loss", "out", "opv2v"):
        if k in raw and (not isinstance(raw[k], str) or not raw[k]):
            raise ValueError(f"{where}: {k} must be a non-empty string, got {raw[k]!r}")
    for k in ("train_samples", "val_samples"):
        if k in raw and (isinstance(raw[k], bool) or not isinstance(raw[k], int) or raw[k] < 1):
            raise ValueError(f"{where}: {k} must be a positive integer, got {raw[k]!r}")
    return raw


def load_plan(path: str | Path, defaults: Mapping) -> list[PlannedPair]:
    """The plan's pairs, fully resolved and checked (nothing is loaded or fitted).

    ``path``: a plan file, or the name of a shipped plan. ``defaults``: the
    command line's values of the pair keys (``protocol``, ``loss``,
    ``recipe``, ``train_samples``, ``val_samples``, ``opv2v``).
    """
    path, base = _locate(path)
    data = _read(path)
    if not isinstance(data, dict) or not isinstance(data.get("pairs"), list) or not data["pairs"]:
        raise ValueError(f'{path}: expected {{"pairs": [...]}} with at least one pair (and optional "defaults")')
    unknown = [k for k in data if k not in ("pairs", "defaults")]
    if unknown:
        raise ValueError(f"{path}: unknown top-level key(s) {', '.join(unknown)}; known: pairs, defaults")
    plan_defaults = _entry(
        f"{path}: defaults", data.get("defaults", {}), tuple(k for k in PAIR_KEYS if k not in ("agent", "out"))
    )
    pairs, seen = [], {}
    for k, raw in enumerate(data["pairs"]):
        where = f"{path}: pairs[{k}]"
        entry = _entry(where, raw, PAIR_KEYS)
        if "agent" not in entry:
            raise ValueError(f"{where}: needs an agent")
        merged = {**defaults, **plan_defaults, **entry}
        merged["recipe"] = {
            **defaults.get("recipe", {}),
            **plan_defaults.get("recipe", {}),
            **entry.get("recipe", {}),
            "loss": merged["loss"],
        }
        recipe = _recipe(where, merged["recipe"])
        out = (base / entry["out"]) if "out" in entry else default_fit_dir(entry["agent"], merged["protocol"], recipe)
        opv2v = merged.get("opv2v")
        if opv2v is not None and ("opv2v" in entry or "opv2v" in plan_defaults):
            opv2v = base / opv2v
        key = Path(out).resolve()
        if key in seen:
            raise ValueError(
                f"{where}: writes the same folder {out} as pairs[{seen[key]}]; give one of them another out"
            )
        seen[key] = k
        pairs.append(
            PlannedPair(
                entry["agent"],
                merged["protocol"],
                Path(out),
                recipe,
                int(merged["train_samples"]),
                int(merged["val_samples"]),
                None if opv2v is None else Path(opv2v),
            )
        )
    return pairs


def deployed_recipes(protocol: str = "protocol", plan: str | Path = DEPLOYED_PLAN, **schedule) -> dict[str, FitRecipe]:
    """Each agent's recipe in ``plan`` (default: the shipped :data:`DEPLOYED_PLAN`) for ``protocol``, with the
    schedule fields given (``epochs``, ``seed``, ...) replacing the plan's: what ``stamp demo`` fits with quick
    settings. Agents the plan does not name are left out (the paper's recipe is ``FitRecipe()``)."""
    defaults = {"protocol": protocol, "loss": "both", "train_samples": 1, "val_samples": 1, "opv2v": None, "recipe": {}}
    unknown = [k for k in schedule if k not in ("epochs", "lr", "lr_drop", "batch_size", "seed")]
    if unknown:
        raise ValueError(
            f"deployed_recipes: {unknown[0]!r} is not a schedule field (epochs, lr, lr_drop, batch_size, seed)"
        )
    return {p.agent: replace(p.recipe, **schedule) for p in load_plan(plan, defaults) if p.protocol == protocol}


def fit_plan(
    pairs: list[PlannedPair],
    *,
    root=None,
    seed: int = 0,
    cache_root=None,
    zoo=None,
    feature_cache: bool = True,
    ranks: Ranks | None = None,
    stage=None,
    notice: Callable[[str], None] | None = None,
    report: Callable[[int, PlannedPair, str, object], None] | None = None,
) -> list[dict]:
    """Fit the pairs in order, skipping those already fitted and valid; returns one summary per pair.

    Every pair's agent and protocol are resolved and checked before the first
    fit starts. ``report(k, pair, event, detail)`` hears ``"skip"`` (detail:
    None), ``"fit"`` (detail: why it is fitted) and ``"done"`` (detail: its
    fit.json content) -- on rank 0 only in a torchrun job.
    """
    ranks = ranks or Ranks()
    report = report if ranks.is_main and report else (lambda *a: None)
    todo = []
    # each distinct protocol, agent and data is loaded once; an agent is let go after its last pair
    cards, agents, data_ids = {}, {}, {}
    last_use = {p.agent: k for k, p in enumerate(pairs)}
    for k, p in enumerate(pairs):  # everything that can be refused is refused now, on every rank alike
        if p.protocol not in cards:
            cards[p.protocol] = load_protocol(p.protocol, zoo)[0]
        card = cards[p.protocol]
        if p.agent not in agents:
            agents[p.agent] = resolve_agent(p.agent, zoo)
        agent = agents[p.agent]
        agent.feature_spec.check_resizable_to(card.feature_spec)
        if ranks.is_main:
            data_key = (p.opv2v, p.train_samples, p.val_samples)
            if data_key not in data_ids:
                data_ids[data_key] = data_identity(p.opv2v, seed, p.train_samples, p.val_samples)
            todo.append(fit_status(p.out, agent, card, p.recipe, data_ids[data_key]))
        else:
            todo.append(None)
        if last_use[p.agent] == k:
            del agents[p.agent]
    todo = ranks.broadcast(todo)
    summary = []
    for k, (p, why) in enumerate(zip(pairs, todo)):
        if why is None:
            if ranks.is_main:  # a job killed between writing fit.json and removing the checkpoint leaves it behind
                shutil.rmtree(p.out / ".checkpoint", ignore_errors=True)
            report(k, p, "skip", None)
            summary.append({"pair": p.label, "out": str(p.out), "status": "skipped"})
            continue
        report(k, p, "fit", why)
        t0 = time.perf_counter()
        fit = fit_adapter(
            p.agent,
            p.protocol,
            p.out,
            p.recipe,
            p.train_samples,
            p.val_samples,
            root=root,
            seed=seed,
            cache_root=cache_root,
            zoo=zoo,
            stage=stage,
            opv2v=p.opv2v,
            feature_cache=feature_cache,
            ranks=ranks,
            notice=notice,
        )
        report(k, p, "done", fit)
        summary.append(
            {"pair": p.label, "out": str(p.out), "status": "fitted", "wall_s": round(time.perf_counter() - t0, 2)}
        )
    return summary
