"""The heterogeneous setting of ``stamp eval hetero``, built from fitted pairs or a groups file.

:func:`hetero_setting` is what the command line calls and what a Python user
calls to get the same setting (agents, groups, pairs, optional onnxruntime
engines and wire codec); :func:`run_hetero` evaluates it over a split::

    run = hetero_setting(fits="exports/fits/protocol")
    result = run_hetero(run, samples=20)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..cfa.groups import resolve_members
from ..cfa.job import FITS_ROOT, fit_dir_name, load_pair
from ..cfa.record import FIT_JSON, read_fit
from ..world.dataset import first_scenes
from ..zoo.registry import load_card, setting_agents
from ..zoo.resolve import resolve_agent
from .hetero import SETTINGS, Group, HeteroSetting, evaluate_hetero

__all__ = ["HeteroRun", "fitted_pairs", "hetero_setting", "run_hetero", "check_wire", "correction_summary"]


@dataclass
class HeteroRun:
    """Everything one heterogeneous evaluation needs, as :func:`hetero_setting` built it."""

    setting: HeteroSetting
    models: dict  # agent name -> model
    rows: list[str]  # the settings to compute (non-collab, collab w/o CFA, STAMP)
    egos: list[str]  # agents scored as ego ([] : all)
    variants: dict = field(default_factory=dict)  # label -> HeteroSetting, extra rows "STAMP (label)"
    fit_dirs: dict = field(default_factory=dict)  # group -> {agent -> fit folder}
    wire_log: list = field(default_factory=list)  # how each wire message was encoded (with engines)
    correction_log: list = field(default_factory=list)  # each torch pose correction's error before and after
    fits: Path | None = None  # the folder of the pairs (None: they come from a groups file)

    @property
    def main_metrics(self) -> dict[str, str]:
        return {n: m.main_metric for n, m in self.models.items() if not self.egos or n in self.egos}


def fitted_pairs(fits: Path, names: Sequence[str], models: dict):
    """``({agent: pair}, {protocol name: card})`` from ``FITS/<agent>/``, each checked against the current weights."""
    pairs, protocols = {}, {}
    for n in names:
        fit_json = Path(fits) / fit_dir_name(n) / FIT_JSON
        if not fit_json.exists():
            raise FileNotFoundError(
                f"{fit_json}: no fit for agent {n} (make it with `stamp fit-adapter {n} --out {fit_json.parent}`)"
            )
        name = read_fit(fit_json).protocol.name
        protocols.setdefault(name, load_card(name))
        pairs[n] = load_pair(fit_json.parent, models[n], protocols[name])[0]
    return pairs, protocols


def _from_fits(models: dict, fits: Path) -> tuple[HeteroSetting, dict]:
    names = list(models)
    pairs, protocols = fitted_pairs(fits, names, models)
    if len(protocols) != 1:
        raise ValueError(
            f"the pairs in {fits} were fitted against different protocols ({', '.join(sorted(protocols))}); use --groups"
        )
    protocol = next(iter(protocols))
    return HeteroSetting(models, {protocol: pairs}), {protocol: {n: Path(fits) / fit_dir_name(n) for n in names}}


def _from_groups(models: dict, groups: Path, say: Callable[[str], None]) -> tuple[HeteroSetting, dict]:
    gf, decisions = resolve_members(groups)
    pairs, group_list, fit_dirs = {}, [], {}
    for rule in gf.rules:
        card = load_card(rule.protocol)
        members = [a for a, (ok, _, _) in decisions[rule.name].items() if ok and a in models]
        pairs[rule.name] = {a: load_pair(decisions[rule.name][a][2], models[a], card)[0] for a in members}
        fit_dirs[rule.name] = {a: decisions[rule.name][a][2] for a in members}
        group_list.append(Group(rule.name, rule.protocol, tuple(members)))
        say(f"group {rule.name} ({rule.protocol}): {', '.join(members) or 'nobody'} admitted")
    return HeteroSetting(models, pairs, group_list), fit_dirs


def check_wire(wire: str, budget_kb: float | None) -> str:
    """The codec name for ``--wire`` (float32/float16 accepted as fp32/fp16), refusing combinations that cannot work."""
    from ..runtime.codecs import DTYPE_CODECS
    from ..runtime.compress import CHOICES

    wire = DTYPE_CODECS.get(wire, wire)
    if wire not in CHOICES:
        raise ValueError(f"--wire {wire!r}: expected one of {', '.join(CHOICES)} (or float32, float16)")
    if budget_kb is not None and not budget_kb > 0:
        raise ValueError(f"--budget-kb must be positive, got {budget_kb}")
    if (wire == "auto" or wire.startswith("sparse-")) and budget_kb is None:
        raise ValueError(f"--wire {wire} needs --budget-kb (how many bytes each message may have)")
    return wire


def _parse_variants(variant: Sequence[str], models: dict) -> dict:
    variants = {}
    for v in variant:
        label, sep, folder = v.partition("=")
        if not sep or not label or not folder:
            raise ValueError(f"--variant {v!r}: expected LABEL=FITS_FOLDER")
        variants[label] = HeteroSetting(models, {"all": fitted_pairs(Path(folder), list(models), models)[0]})
    return variants


def _check_names(settings: Sequence[str], agents: Sequence[str], egos: Sequence[str]) -> tuple[list[str], list[str]]:
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise ValueError(f"--setting {unknown[0]!r}: expected one of {', '.join(SETTINGS)}")
    names = list(agents) or setting_agents()
    unknown_egos = [e for e in egos if e not in names]
    if unknown_egos:
        raise ValueError(f"--ego {unknown_egos[0]!r} is not one of the agents of the setting ({', '.join(names)})")
    return [s for s in SETTINGS if s in settings] if settings else list(SETTINGS), names


def hetero_setting(
    fits: str | Path | None = None,
    groups: str | Path | None = None,
    agents: Sequence[str] = (),
    egos: Sequence[str] = (),
    settings: Sequence[str] = (),
    variants: Sequence[str] = (),
    runtime: str | Path | None = None,
    agent_packs: str | Path = Path("exports/agents"),
    wire: str = "fp32",
    budget_kb: float | None = None,
    root=None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
    compensate: bool = False,
    correct: bool = False,
) -> HeteroRun:
    """The heterogeneous setting: ``agents`` (default the zoo's four) with the pairs in ``fits`` (one group of
    everyone, default ``exports/fits/protocol``) or the groups of ``groups``; ``variants`` are ``LABEL=FITS``
    extra rows; with ``runtime`` (a packs folder), STAMP also runs through onnxruntime engines and real wire
    messages of codec ``wire`` (packs exported there when missing or stale). ``compensate`` adds the rows
    ``STAMP (motion compensated)`` (messages brought forward to the ego's frame time, on sequences) and
    ``correct`` the rows ``STAMP (pose corrected)``, in torch and, with ``runtime``, through the engines."""
    say = say or (lambda msg: None)
    if fits is not None and groups is not None:
        raise ValueError("give --fits (one group of everyone) or --groups FILE, not both")
    rows, names = _check_names(settings, agents, egos)
    wire = check_wire(wire, budget_kb) if runtime is not None else wire
    models = {n: resolve_agent(n) for n in names}
    fits = None if groups is not None else Path(fits) if fits is not None else FITS_ROOT / "protocol"
    setting, fit_dirs = _from_fits(models, fits) if fits is not None else _from_groups(models, Path(groups), say)
    run = HeteroRun(setting, models, rows, list(egos), _parse_variants(variants, models), fit_dirs, fits=fits)
    extra = _time_and_pose(compensate, correct)
    for label, flags in extra.items():
        log = run.correction_log if flags.get("correct") else None
        run.variants[label] = HeteroSetting(models, setting.pairs, setting.groups, correction_log=log, **flags)
    if runtime is not None:
        from .packs import engines_for

        engines = engines_for(fit_dirs, runtime, root=root, seed=seed, say=say, agents=models, agents_root=agent_packs)
        for label, flags in {"": {}, **extra}.items():
            run.variants[f"onnxruntime, {label}" if label else "onnxruntime"] = HeteroSetting(
                models,
                setting.pairs,
                setting.groups,
                engines=engines,
                codec=wire,
                budget_bytes=None if budget_kb is None else int(budget_kb * 1000),
                wire_log=run.wire_log,
                **flags,
            )
    return run


def _time_and_pose(compensate: bool, correct: bool) -> dict[str, dict]:
    """The extra rows' labels and their HeteroSetting flags."""
    rows = {}
    if compensate:
        rows["motion compensated"] = {"compensate": True}
    if correct:
        rows["pose corrected"] = {"correct": True}
    return rows


def run_hetero(
    run: HeteroRun,
    split: str = "test",
    samples: int | None = None,
    sigmas: Sequence[float] = (0.0, 0.2, 0.4),
    root=None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    scenes=None,
    latencies: Sequence[int] = (),
) -> dict:
    """Evaluate ``run`` on the first ``samples`` scenes of ``split`` (generated when the split holds fewer; every scene
    it holds when ``samples`` is None), or on ``scenes`` when given: the result of
    :func:`~stamp_deploy.evaluate.hetero.evaluate_hetero` (rows per ego and pose-noise level). With ``latencies``
    (milliseconds), on the split's sequences instead (``scenes``: the sequences), at clean poses: the result of
    :func:`~stamp_deploy.evaluate.latency.evaluate_latency` (rows per ego and latency)."""
    if latencies:
        from ..world.dataset import first_sequences
        from .latency import evaluate_latency

        sequences = scenes if scenes is not None else first_sequences(split, samples, root=root, seed=seed)
        return evaluate_latency(
            run.setting,
            sequences,
            latencies,
            progress=progress,
            settings=run.rows,
            variants=run.variants,
            egos=run.egos or None,
        )
    scenes = scenes if scenes is not None else first_scenes(split, samples, root=root, seed=seed)
    return evaluate_hetero(
        run.setting,
        scenes,
        sigmas=sigmas,
        seed=seed,
        progress=progress,
        settings=run.rows,
        variants=run.variants,
        egos=run.egos or None,
    )


def correction_summary(log: list) -> dict:
    """``{"sigma=S": {...}}``: the mean registration error of the messages before and after their pose correction
    (metres over the ego's grid, heading degrees) and how many were corrected, per noise level."""
    out = {}
    for sigma in sorted({e["sigma"] for e in log}):
        rows = [e for e in log if e["sigma"] == sigma]
        out[f"sigma={sigma}"] = {
            "messages": len(rows),
            "corrected": sum(e["reason"] == "corrected" for e in rows),
            "beyond_bound": sum(e["reason"] == "beyond-bound" for e in rows),
            **{
                f"{when}_{unit}": round(float(np.mean([e[when][unit] for e in rows])), 3)
                for when in ("before", "after")
                for unit in ("m", "deg")
            },
        }
    return out
