"""``stamp bench bandwidth``: every agent's task metric against the bytes of each broadcast message.

The heterogeneous evaluation (:mod:`.hetero`) with STAMP through the runtime
engines and real wire messages, one row per message encoding, all rows in one
pass over the scenes (every model encodes each scene once):

* ``fp32`` (the reference), ``fp16``, ``int8``, ``sparse-fp16`` and
  ``sparse-int8`` under byte budgets, through the zoo protocol's packs;
* the compressed protocol (``protocol-c16``, 16 channels) through its own packs,
  at ``fp32`` and ``int8``;
* optionally, the int8 twins of the zoo protocol's packs (``stamp export --int8``)
  with fp32 and compressed messages.

Budgets are given at the paper's protocol shape (64x128x128). The zoo's
protocol is 64x64x64, a quarter of the cells, so a message is evaluated with
the budget scaled by the cell-count ratio; the header (per-channel scales,
zero points and fill values) does not shrink with the grid, so at the zoo
shape it takes a larger share of the budget and fewer cells fit than at the
paper shape: the evaluation is conservative. A message's bytes *at the paper
shape* are then computed exactly for the same codec and the same fraction of
cells (same channels, so the same per-channel header numbers).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..cfa.job import FITS_ROOT, fit_dir_name, load_pair
from ..cfa.record import FIT_JSON
from ..export.bench import PAPER_PROTOCOL
from ..export.exporter import PACKS_ROOT
from ..runtime.codecs import get_codec, message_size
from ..runtime.engine import Engine
from ..world.dataset import first_scenes
from ..zoo.registry import load_card, setting_agents
from ..zoo.resolve import resolve_agent
from .hetero import Group, HeteroSetting, evaluate_hetero
from .packs import engines_for

__all__ = [
    "PAPER_CELLS",
    "DEFAULT_BUDGETS_KB",
    "RowSpec",
    "default_rows",
    "paper_bytes",
    "bandwidth_bench",
    "bandwidth_plot",
]

PAPER_CELLS = PAPER_PROTOCOL.height * PAPER_PROTOCOL.width  # the paper's protocol grid (64 x 128 x 128)
KB = 1000  # budgets are in kilobytes of 1000 bytes (250 KB = 250,000 bytes)
DEFAULT_BUDGETS_KB = (250.0, 125.0, 62.5)
TOLERANCE = 0.01


class RowSpec:
    """One row: a protocol's packs (their fp32 models, or their int8 twins), a codec, and a budget at the
    paper shape (KB) or none."""

    def __init__(self, protocol: str, codec: str, budget_kb: float | None = None, precision: str = "fp32"):
        if precision not in ("fp32", "int8"):
            raise ValueError(f"precision {precision!r}: expected fp32 or int8")
        self.protocol, self.codec, self.budget_kb, self.precision = protocol, codec, budget_kb, precision

    @property
    def label(self) -> str:
        base = self.codec if self.protocol == "protocol" else f"{self.protocol} {self.codec}"
        base = base if self.precision == "fp32" else f"int8 packs, {base}"
        return base + (f" @{self.budget_kb:g} KB" if self.budget_kb is not None else "")


def default_rows(
    budgets_kb: Sequence[float] = DEFAULT_BUDGETS_KB, compressed: str | None = "protocol-c16", int8_packs: bool = False
) -> list[RowSpec]:
    rows = [RowSpec("protocol", c) for c in ("fp32", "fp16", "int8")]
    rows += [RowSpec("protocol", "sparse-int8", b) for b in budgets_kb]
    rows += [RowSpec("protocol", "sparse-fp16", budgets_kb[0])] if budgets_kb else []
    if compressed:
        rows += [RowSpec(compressed, "fp32"), RowSpec(compressed, "int8")]
    if int8_packs:
        rows += [RowSpec("protocol", "fp32", precision="int8")]
        rows += [RowSpec("protocol", "sparse-int8", budgets_kb[0], precision="int8")] if budgets_kb else []
    return rows


def paper_bytes(encoding, channels: int, header_bytes: int) -> int:
    """Bytes of the same encoding at the paper's grid: the same codec, the same fraction of cells,
    the same header (same channels, so the same per-channel numbers)."""
    codec = get_codec(encoding.codec)
    cells = None if not codec.sparse else int(round(encoding.density * PAPER_CELLS))
    return message_size(
        codec, (1, channels, PAPER_PROTOCOL.height, PAPER_PROTOCOL.width), cells=cells, header=header_bytes
    )


def _setting(
    protocol: str,
    names: list[str],
    models: dict,
    fits_root: Path,
    packs_root: Path,
    root,
    seed,
    say,
    zoo,
    precision: str = "fp32",
) -> tuple:
    card = load_card(protocol, zoo)
    members = [n for n in names if (fits_root / protocol / fit_dir_name(n) / FIT_JSON).exists()]
    if not members:
        raise FileNotFoundError(
            f"{fits_root / protocol}: no fitted pairs (make them with `stamp fit-adapter AGENT --protocol {protocol}`)"
        )
    dirs = {n: fits_root / protocol / fit_dir_name(n) for n in members}
    pairs = {n: load_pair(dirs[n], models[n], card)[0] for n in members}
    engines = engines_for({protocol: dirs}, packs_root, root=root, seed=seed, say=say, precision=precision)
    for n in names:  # outside this group: sends and receives nothing, fuses its own feature alone
        engines.setdefault(
            n, Engine(accept_unsigned=True, freshness_s=None)
        )  # as engines_for: replayed synthetic traffic
    return card, [Group(protocol, protocol, tuple(members))], {protocol: pairs}, engines


def _bench_agents(
    agents: Sequence[str] | None, protocols: list[str], fits_root: Path, zoo, say: Callable[[str], None]
) -> tuple[list[str], dict[str, list[str]]]:
    """The agents of the bench and the zoo agents left out (each with the protocols it has no pair for)."""
    left_out: dict[str, list[str]] = {}
    if agents:
        names = list(agents)
    else:
        names = []
        for name in setting_agents(zoo):
            missing = [p for p in protocols if not (fits_root / p / fit_dir_name(name) / FIT_JSON).exists()]
            if missing:
                left_out[name] = missing
            else:
                names.append(name)
        for n, missing in left_out.items():
            say(f"{n}: left out (no pair for {', '.join(missing)})")
    if len(names) < 2:
        raise FileNotFoundError(
            f"{fits_root}: the bench needs pairs of at least two agents for {', '.join(protocols)}, "
            f"found {names or 'none'}"
        )
    return names, left_out


def _row_variants(rows: list[RowSpec], built: dict, models: dict) -> tuple[dict, dict]:
    """One runtime setting per row (its codec, its budget scaled to the zoo shape, a wire log); returns
    (variants, logs). Sets each row's ``zoo_budget`` and ``channels``."""
    variants, logs = {}, {}
    for r in rows:
        card, groups, pairs, engines = built[r.protocol, r.precision]
        fs = card.feature_spec
        zoo_cells = fs.height * fs.width
        budget = None if r.budget_kb is None else int(r.budget_kb * KB * zoo_cells / PAPER_CELLS)
        logs[r.label] = []
        variants[r.label] = HeteroSetting(
            models, pairs, groups, engines=engines, codec=r.codec, budget_bytes=budget, wire_log=logs[r.label]
        )
        r.zoo_budget, r.channels = budget, fs.channels
    return variants, logs


def _row_report(r: RowSpec, log: list, block: dict, names: list[str], metrics: dict, ref: dict) -> dict:
    """One row of the report: its metrics, their change against the reference, its messages' bytes."""
    per_agent = {n: block[f"STAMP ({r.label})"][n][metrics[n]] for n in names}
    delta = {n: per_agent[n] - ref[n] for n in names}
    paper = [paper_bytes(e, r.channels, e.header_bytes) for e in log]
    return {
        "label": r.label,
        "protocol": r.protocol,
        "codec": r.codec,
        "precision": r.precision,
        "channels": r.channels,
        "budget_kb_paper": r.budget_kb,
        "budget_bytes_zoo": r.zoo_budget,
        "messages": len(log),
        "chosen": dict(Counter(e.codec for e in log)),
        "density_mean": float(np.mean([e.density for e in log])) if log else None,
        "bytes_zoo_mean": float(np.mean([e.bytes for e in log])) if log else None,
        "bytes_zoo_max": int(max(e.bytes for e in log)) if log else None,
        "bytes_paper_mean": float(np.mean(paper)) if paper else None,
        "bytes_paper_max": int(max(paper)) if paper else None,
        "metrics": per_agent,
        "delta_vs_fp32": delta,
        "max_abs_delta": max(abs(v) for v in delta.values()),
        "worst_change": min(delta.values()),
        "within_tolerance": all(abs(v) <= TOLERANCE for v in delta.values()),
        "no_loss_beyond_tolerance": all(v >= -TOLERANCE for v in delta.values()),
    }


def _smallest(out_rows: list[dict], flag: str) -> str | None:
    """Label of the row with the fewest bytes per message (paper shape) among those where ``flag`` holds."""
    ok = [r for r in out_rows[1:] if r[flag] and r["bytes_paper_max"] is not None]
    return min(ok, key=lambda r: r["bytes_paper_max"])["label"] if ok else None


def bandwidth_bench(
    scenes: int = 50,
    rows: list[RowSpec] | None = None,
    sigma: float = 0.0,
    fits_root: str | Path = FITS_ROOT,
    packs_root: str | Path = PACKS_ROOT,
    int8_packs_root: str | Path | None = None,
    agents: Sequence[str] | None = None,
    root=None,
    seed: int = 0,
    split: str = "test",
    progress: Callable[[int], None] | None = None,
    say: Callable[[str], None] | None = None,
    zoo=None,
) -> dict:
    """Task metric of every agent per message encoding (rows), with bytes per message at the zoo and paper shapes.

    ``agents`` (default: every zoo agent with a pair for each protocol of the rows, so that every row has the
    same collaborators) are zoo names or ``package.module:factory``; their pairs are
    ``fits_root/PROTOCOL/AGENT``, their packs ``packs_root/PROTOCOL--AGENT`` (exported when missing or stale).
    An agent without a pair for a row's protocol is outside that row's group: it neither sends nor receives.
    """
    say = say or (lambda msg: None)
    fits_root, packs_root = Path(fits_root), Path(packs_root)
    rows = rows if rows is not None else default_rows()
    if not rows or rows[0].label != "fp32":
        raise ValueError("the first row must be the reference: the zoo protocol's fp32 messages")
    protocols = list(dict.fromkeys(r.protocol for r in rows))
    names, left_out = _bench_agents(agents, protocols, fits_root, zoo, say)
    models = {n: resolve_agent(n, zoo) for n in names}
    if any(r.precision == "int8" for r in rows) and int8_packs_root is None:
        raise ValueError("rows with int8 packs need int8_packs_root (a folder for packs exported with --int8)")
    built = {(r.protocol, r.precision): None for r in rows}
    for p, prec in built:
        built[p, prec] = _setting(
            p,
            names,
            models,
            fits_root,
            packs_root if prec == "fp32" else Path(int8_packs_root),
            root,
            seed,
            say,
            zoo,
            prec,
        )
    base_card, base_groups, base_pairs, _ = built["protocol", "fp32"]
    base = HeteroSetting(models, base_pairs, base_groups)
    variants, logs = _row_variants(rows, built, models)
    test = first_scenes(split, scenes, root, seed)
    result = evaluate_hetero(
        base, test, sigmas=(sigma,), seed=seed, progress=progress, settings=("non-collab",), variants=variants
    )
    block = result[f"sigma={sigma}"]
    metrics = {n: m.main_metric for n, m in models.items()}
    ref = {n: block[f"STAMP ({rows[0].label})"][n][metrics[n]] for n in names}
    out_rows = [
        {
            "label": "non-collab",
            "protocol": None,
            "codec": None,
            "metrics": {n: block["non-collab"][n][metrics[n]] for n in names},
        }
    ]
    out_rows += [_row_report(r, logs[r.label], block, names, metrics, ref) for r in rows]
    return {
        "split": split,
        "scenes": len(test),
        "sigma": sigma,
        "agents": names,
        "main_metrics": metrics,
        "reference": rows[0].label,
        "tolerance": TOLERANCE,
        "kb": KB,
        "paper_cells": PAPER_CELLS,
        "zoo_protocol": base_card.name,
        "zoo_shape": [1, base_card.feature_spec.channels, base_card.feature_spec.height, base_card.feature_spec.width],
        "groups": {p: list(b[1][0].members) for (p, _), b in built.items()},
        "left_out": {n: f"no pair for {', '.join(m)}" for n, m in left_out.items()},
        "rows": out_rows,
        "smallest_within_tolerance": _smallest(out_rows, "within_tolerance"),
        "smallest_without_loss": _smallest(out_rows, "no_loss_beyond_tolerance"),
    }


def bandwidth_plot(report: dict, out: str | Path) -> Path:
    """PNG: each agent's metric against bytes per message at the paper shape (left), and its change vs fp32 (right).

    One colour per agent; the line runs through the zoo protocol's fp32, fp16, int8 and sparse-int8
    messages, triangles are sparse-fp16, squares the compressed protocol."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from ..world.preview import save_figure

    rows = [r for r in report["rows"] if r.get("bytes_paper_mean")]
    series = {  # name: (rows, marker, line style)
        "zoo protocol: fp32, fp16, int8, sparse-int8": (
            [
                r
                for r in rows
                if r["protocol"] == "protocol" and r["codec"] != "sparse-fp16" and r.get("precision", "fp32") == "fp32"
            ],
            "o",
            "-",
        ),
        "zoo protocol: sparse-fp16": (
            [r for r in rows if r["protocol"] == "protocol" and r["codec"] == "sparse-fp16"],
            "^",
            "none",
        ),
        "compressed protocol": ([r for r in rows if r["protocol"] != "protocol"], "s", "none"),
        "int8 packs": ([r for r in rows if r.get("precision") == "int8"], "D", "none"),
    }
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    handles = []
    for i, n in enumerate(report["agents"]):
        colour = colours[i % len(colours)]
        handles.append(
            Line2D([], [], color=colour, marker="o", label=f"{n.split('-')[0]} ({report['main_metrics'][n]})")
        )
        for picked, marker, style in series.values():
            pts = sorted((r["bytes_paper_mean"] / KB, r["metrics"][n], r["delta_vs_fp32"][n]) for r in picked)
            if pts:
                x, y, d = zip(*pts)
                axes[0].plot(x, y, marker=marker, linestyle=style, color=colour)
                axes[1].plot(x, d, marker=marker, linestyle=style, color=colour)
    handles += [
        Line2D([], [], color="black", marker=m, linestyle=ls, label=name)
        for name, (picked, m, ls) in series.items()
        if picked
    ]
    for ax in axes:
        ax.set_xscale("log")
        ax.axvline(250, color="grey", linestyle=":", linewidth=1)
        ax.set_xlabel("bytes per message at the paper's 64x128x128 protocol (KB, log)")
    axes[1].axhspan(-report["tolerance"], report["tolerance"], color="green", alpha=0.12)
    axes[0].set_ylabel("task metric")
    axes[1].set_ylabel(f"change vs {report['reference']} messages")
    axes[0].legend(handles=handles, fontsize=8)
    fig.suptitle(
        f"STAMP through the runtime: task metric vs bytes per message ({report['scenes']} {report['split']} scenes, "
        f"pose noise {report['sigma']}; dotted: 250 KB)"
    )
    return save_figure(fig, out)
