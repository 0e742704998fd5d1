"""Checking a pack before it is written (the second of export's three steps, between :mod:`.make` and :mod:`.write`).

A twin is judged by the downstream task metric against the fp32 models on
test scenes handed in, within its pack kind's tolerance
(:data:`stamp_deploy.pack.io.TWINS`: 0.005 for fp16 twins, 0.01 for int8
ones); one beyond it refuses the export with a :class:`PackError`. An int8
twin's golden error on this CPU is recorded too (:func:`record_golden_check`),
so the engine can check it again on the CPU that loads it
(:mod:`stamp_deploy.runtime.golden`).
"""

from __future__ import annotations

from typing import Sequence

from ..pack.io import PAIR
from ..pack.manifest import PackError
from ..results import machine_summary
from ..runtime.golden import golden_error, load_tolerance
from ..runtime.sessions import new_session
from .make import FittedPair, PackModels
from .parity import task_comparison

__all__ = ["check_twin", "record_golden_check"]


def check_twin(
    made: PackModels, twin: str, loaded: FittedPair, scenes: Sequence, reference: dict | None = None
) -> dict:
    """The task metrics of ``made``'s ``twin`` models against its fp32 ones on ``scenes``; recorded as the
    twin's ``task_metric`` in ``made.records`` and returned. ``reference``: the fp32 metrics when already
    measured on the same scenes (the ``fp32`` of an earlier check).

    Raises :class:`PackError` when the twin moves a metric by more than its tolerance."""
    tolerance = PAIR.twin(twin).task_tolerance
    cmp = task_comparison(
        made.pair(), made.pair(twin), loaded.agent, loaded.protocol, scenes, tolerance, twin, ref_metrics=reference
    )
    deltas = cmp["abs_difference"]
    worst = max(deltas.values())
    # as before the split: the two rules differ only where the first difference is NaN (a metric undefined on these scenes)
    refused = worst > tolerance if twin == "fp16" else not cmp["ok"]
    if refused:
        raise PackError(
            f"{twin} twins change the task metric by {worst:.4f} (> {tolerance}) on {len(scenes)} test scenes: {deltas}"
        )
    made.records[twin]["task_metric"] = {k: v for k, v in cmp.items() if k != "ok"}
    return made.records[twin]["task_metric"]


def record_golden_check(made: PackModels, twin: str) -> dict:
    """Each ``twin`` model's golden error on this CPU (against the recorded fp32 torch outputs) and the tolerance
    a loading CPU is held to, recorded as the twin's ``golden_check`` in ``made.records`` and returned."""
    error, tolerance = {}, {}
    for role in PAIR.roles:
        key = PAIR.key(role, twin)
        names = [vi.name for vi in made.graphs[key].graph.input]
        error[key] = round(golden_error(new_session(made.blobs[key]), made.golden, role, names), 6)
        tolerance[key] = round(load_tolerance(error[key]), 6)
    made.records[twin]["golden_check"] = {"cpu": machine_summary(), "max_rel": error, "load_tolerance": tolerance}
    return made.records[twin]["golden_check"]
