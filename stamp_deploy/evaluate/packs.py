"""Packs for an evaluation through the runtime: one engine per agent, holding
that agent's pack for every group it belongs to and its agent pack (fusion +
decoder), each exported when missing or stale."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..atomic import sha256_file
from ..export.agent_pack import AGENTS_ROOT, agent_pack_current, export_agent_pack
from ..export.exporter import default_pack_name, export_pack
from ..pack.manifest import PackError, load_manifest
from ..runtime.engine import Engine

__all__ = ["engines_for"]


def _current(pack_dir: Path, fit_dir: Path, precision: str = "fp32") -> bool:
    """The pack exists, was exported from exactly this fit's weights and has the models of ``precision``."""
    try:
        m = load_manifest(pack_dir)
    except PackError:
        return False
    if precision != "fp32" and f"adapter.{precision}" not in m.models:
        return False
    return m.files.get(m.source.file) == sha256_file(fit_dir / "pair.safetensors")


def engines_for(fit_dirs: dict[str, dict[str, Path]], packs_root: str | Path, root=None, seed: int = 0,
                say: Callable[[str], None] | None = None, agents: dict | None = None,
                agents_root: str | Path | None = None, precision: str = "fp32") -> dict[str, Engine]:
    """``{agent: Engine}`` from ``fit_dirs[group][agent]``; packs live in ``packs_root/GROUP--AGENT``.

    The engines run the models of ``precision`` (``fp32``, or the ``fp16`` or ``int8`` twins: a pack
    without them is exported again, with them).

    With ``agents`` (``{name: model}``), every zoo-style agent's engine also
    loads its agent pack from ``agents_root/NAME`` (default ``exports/agents``),
    so its fusion and decoder run in onnxruntime too."""
    say = say or (lambda msg: None)
    packs_root = Path(packs_root)
    engines: dict[str, Engine] = {}
    for group, members in fit_dirs.items():
        for agent, fit_dir in members.items():
            name = default_pack_name(agent, group)
            pack_dir = packs_root / name
            if not _current(pack_dir, Path(fit_dir), precision):
                twins = "" if precision == "fp32" else f" with {precision} twins"
                say(f"exporting {fit_dir}{twins} -> {pack_dir}")
                export_pack(fit_dir, pack_dir, name=name, group=group, fp16=precision == "fp16", int8=precision == "int8",
                            root=root, seed=seed)
            engines.setdefault(agent, Engine(precision=precision)).load(pack_dir)
    for agent, model in (agents or {}).items():
        if agent not in engines or not hasattr(model, "to_ego"):
            continue  # a user's own model: its fusion and decoder stay in its own hands
        pack_dir = Path(agents_root or AGENTS_ROOT) / Path(agent).name
        if not agent_pack_current(pack_dir, model):
            say(f"exporting {agent}'s fusion + decoder -> {pack_dir}")
            export_agent_pack(agent, pack_dir, root=root, seed=seed)
        engines[agent].load_agent(pack_dir)
    return engines
