"""`stamp export-agent`: a vehicle's own fusion + decoder in ONNX."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors

console = Console()


@clean_errors
def export_agent(
    agent: str = typer.Argument(..., help="A zoo agent (its fusion layer and decoder are exported)."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Agent pack folder (default exports/agents/AGENT); replaced atomically."
    ),
    golden: int = typer.Option(
        1, help="Test scenes recorded as golden samples (each gives a collaborative and an ego-alone input)."
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
) -> None:
    """Export an agent's fusion layer + decoder as an agent pack (one ONNX graph, dynamic number of agents)."""
    from stamp_deploy.export.agent_pack import AGENTS_ROOT, export_agent_pack

    m = export_agent_pack(
        agent, out, golden_scenes=golden, root=root, seed=seed, stage=lambda msg: console.print(f"[dim]{msg}...[/]")
    )
    worst = max(d["max_abs"] for d in m.parity["checks"].values())
    outs = ", ".join(f"{o.name} {o.shape}" for o in m.model.outputs)
    console.print(
        f"agent pack {m.name} -> {out or AGENTS_ROOT / m.name}: fusion_decoder.onnx {m.model.size_bytes:,} bytes, "
        f"input {m.model.input.name} {m.model.input.shape} (-1: agents), outputs {outs}; "
        f"onnxruntime vs torch max abs {worst:.1e}",
        highlight=False,
    )
