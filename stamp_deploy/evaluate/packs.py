"""Packs for an evaluation through the runtime: one engine per agent, holding
that agent's pack for every group it belongs to and its agent pack (fusion +
decoder), each exported when missing or stale (:func:`stamp_deploy.export.exporter.ensure_pack`,
:func:`stamp_deploy.export.agent_pack.ensure_agent_pack`)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..export.agent_pack import ensure_agent_pack
from ..export.exporter import ensure_pack
from ..export.guard_profile import GUARD_SCENES
from ..runtime.engine import Engine

__all__ = ["engines_for"]


def engines_for(
    fit_dirs: dict[str, dict[str, Path]],
    packs_root: str | Path,
    root=None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
    agents: dict | None = None,
    agents_root: str | Path | None = None,
    precision: str = "fp32",
    guard_scenes: int = GUARD_SCENES,
) -> dict[str, Engine]:
    """``{agent: Engine}`` from ``fit_dirs[group][agent]``; packs live in ``packs_root/GROUP--AGENT``.

    The engines run the models of ``precision`` (``fp32``, or the ``fp16`` or ``int8`` twins: a pack
    without them is exported again, with them); each pack's guard is calibrated on the group's traffic of
    ``guard_scenes`` validation scenes.

    With ``agents`` (``{name: model}``), every zoo-style agent's engine also
    loads its agent pack from ``agents_root/NAME`` (default ``exports/agents``),
    so its fusion and decoder run in onnxruntime too."""
    engines: dict[str, Engine] = {}
    for group, members in fit_dirs.items():
        for agent, fit_dir in members.items():
            others = [d for a, d in members.items() if a != agent]  # the group's traffic calibrates the pack's guard
            pack_dir = ensure_pack(
                fit_dir,
                packs_root,
                agent,
                group,
                precision,
                root=root,
                seed=seed,
                say=say,
                members=others,
                guard_scenes=guard_scenes,
            )
            # an evaluation replays the same synthetic scenes: unsigned messages stamped 0.0, each sent to several egos;
            # its STAMP rows measure collaboration itself (stamp eval robust measures the guard)
            engines.setdefault(
                agent, Engine(precision=precision, accept_unsigned=True, freshness_s=None, guard=False)
            ).load(pack_dir)
    for agent, model in (agents or {}).items():
        if agent not in engines or not hasattr(model, "to_ego"):
            continue  # a user's own model: its fusion and decoder stay in its own hands
        engines[agent].load_agent(ensure_agent_pack(agent, model, agents_root, root=root, seed=seed, say=say))
    return engines
