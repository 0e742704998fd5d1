"""`stamp export-agent` and the agent-pack side of `stamp verify`: a vehicle's own fusion + decoder in ONNX."""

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
    out: Optional[Path] = typer.Option(None, "--out", help="Agent pack folder (default exports/agents/AGENT); replaced atomically."),
    golden: int = typer.Option(1, help="Test scenes recorded as golden samples (each gives a collaborative and an ego-alone input)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
) -> None:
    """Export an agent's fusion layer + decoder as an agent pack (one ONNX graph, dynamic number of agents)."""
    from stamp_deploy.export.agent_pack import AGENTS_ROOT, export_agent_pack

    m = export_agent_pack(agent, out, golden_scenes=golden, root=root, seed=seed,
                          stage=lambda msg: console.print(f"[dim]{msg}...[/]"))
    worst = max(d["max_abs"] for d in m.parity["checks"].values())
    outs = ", ".join(f"{o.name} {o.shape}" for o in m.model.outputs)
    console.print(f"agent pack {m.name} -> {out or AGENTS_ROOT / m.name}: fusion_decoder.onnx {m.model.size_bytes:,} bytes, "
                  f"input {m.model.input.name} {m.model.input.shape} (-1: agents), outputs {outs}; "
                  f"onnxruntime vs torch max abs {worst:.1e}", highlight=False)


def verify_agent(pack_dir: Path, trust: Optional[Path], as_json: bool) -> None:
    """`stamp verify` for an agent pack: integrity, then the golden samples and the torch model against onnxruntime."""
    from stamp_deploy.export.agent_pack import agent_parity_report
    from stamp_deploy.pack.integrity import check_agent_pack

    from .pack import finish_report

    manifest, problems = check_agent_pack(pack_dir, trust)
    report: dict = {"pack": str(pack_dir), "kind": "agent", "integrity": {"ok": not problems, "problems": problems}}
    if manifest is not None and not problems:
        report["parity"] = agent_parity_report(pack_dir, manifest)
        report["signed"] = trust is not None

    def details() -> None:
        console.print(f"[green]integrity ok[/]: agent pack {manifest.name}, {len(manifest.files)} files, digests match, "
                      "no external data, default domain only, graph matches the manifest"
                      + (f", signature by {trust.name} valid" if trust else ""), highlight=False)
        par = report["parity"]
        for check, d in par["checks"].items():
            mark = "[green]ok[/]" if d["ok"] else "[red]FAIL[/]"
            console.print(f"{mark} {check:<40} max abs {d['max_abs']:.3e}  max rel {d['max_rel']:.3e}  ({par['tolerance']})",
                          highlight=False)
        console.print(f"torch side: {par['torch']}", highlight=False)

    finish_report(report, problems, not problems and report.get("parity", {}).get("ok", False), as_json, details)
