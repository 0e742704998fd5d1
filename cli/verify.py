"""`stamp verify`: integrity and torch/ONNX parity of a group pack or an agent pack.

Integrity and the signature need no torch; parity needs the training side (the `train` extra) and is skipped,
with a note, where it is not installed (a vehicle), unless `--parity` asks for it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors, err_console, missing_extra
from .report import int8_metric_changes

console = Console()


def _training_side_missing() -> str | None:
    """The module of the `train` extra that parity needs and cannot import here, or None when it can."""
    try:
        import stamp_deploy.export.agent_pack  # noqa: F401  (torch, the zoo, the world: what parity runs on)
        import stamp_deploy.export.parity  # noqa: F401
    except ModuleNotFoundError as exc:
        if missing_extra(exc) != "train":
            raise
        return exc.name
    return None


@clean_errors
def verify(
    pack_dir: Path = typer.Argument(..., help="Pack folder."),
    trust: Optional[Path] = typer.Option(None, "--trust", help="Public key the pack must be signed with."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
    task_scenes: int = typer.Option(
        50, "--task-scenes", help="Test scenes for the int8 twins' task metric (measured now)."
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root (for the int8 task metric)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (for the int8 task metric)."),
    parity: Optional[bool] = typer.Option(
        None,
        "--parity/--no-parity",
        help="Check torch/ONNX parity (needs the train "
        "extra). Default: when the training side is installed; else integrity only.",
    ),
) -> None:
    """Check a pack's integrity (digests, files, ONNX graphs vs manifest, signature) and torch/ONNX parity.

    int8 twins are judged by the downstream task metric (within 0.01 of the fp32 models, measured now on
    test scenes); their elementwise differences are reported too.

    Works on group packs (`stamp export`) and agent packs (`stamp export-agent`). Without the training side
    (a vehicle install) integrity and signature are checked and parity is skipped."""
    from stamp_deploy.export.verify import verify_report

    missing = _training_side_missing() if parity is not False else None
    if missing and parity:
        raise ValueError(
            f"--parity needs the training side (no module named {missing!r}): pip install 'stamp-deploy[train]'"
        )
    run_parity = parity is not False and not missing
    report, manifest = verify_report(pack_dir, trust, task_scenes=task_scenes, root=root, seed=seed, parity=run_parity)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        for p in report["integrity"]["problems"]:
            console.print(f"[red]FAIL[/] {p}", highlight=False)
        if report["integrity"]["ok"]:
            (_agent_details if report.get("kind") == "agent" else _pair_details)(report, manifest, trust)
    if not run_parity and report["integrity"]["ok"]:
        why = (
            f": the training side is not installed (no module named {missing!r}; pip install 'stamp-deploy[train]')"
            if missing
            else " (--no-parity)"
        )
        err_console.print(
            f"parity not checked{why}; integrity" + (" and signature" if trust else "") + " checked",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    raise typer.Exit(0 if report["ok"] else 1)


def _mark(ok) -> str:
    return "[dim]info[/]" if ok is None else "[green]ok[/]" if ok else "[red]FAIL[/]"


def _pair_details(report: dict, manifest, trust: Optional[Path]) -> None:
    console.print(
        f"[green]integrity ok[/]: {len(manifest.files)} files, digests match, no external data, default domain only, "
        f"graphs match the manifest" + (f", signature by {trust.name} valid" if trust else ""),
        highlight=False,
    )
    for key, r in (report["parity"] or {}).get("models", {}).items():
        for check, d in r["checks"].items():
            console.print(
                f"{_mark(d['ok'])} {key:<14} {check:<32} max abs {d['max_abs']:.3e}  max rel {d['max_rel']:.3e}  "
                f"({r['tolerance']})",
                highlight=False,
            )
    if manifest.fp16:
        console.print(
            "fp16 task metric difference (recorded at export): "
            + ", ".join(f"{k} {v:.4f}" for k, v in manifest.fp16["task_metric"]["abs_difference"].items()),
            highlight=False,
        )
    if "int8_task_metric" in report:
        t = report["int8_task_metric"]
        console.print(
            f"{_mark(t['ok'])} int8 task metric on {t['scenes']} test scenes, fp32 -> int8 (within {t['tolerance']}): "
            + int8_metric_changes(t),
            highlight=False,
        )


def _agent_details(report: dict, manifest, trust: Optional[Path]) -> None:
    console.print(
        f"[green]integrity ok[/]: agent pack {manifest.name}, {len(manifest.files)} files, digests match, "
        "no external data, default domain only, graph matches the manifest"
        + (f", signature by {trust.name} valid" if trust else ""),
        highlight=False,
    )
    par = report["parity"]
    if par is None:
        return
    for check, d in par["checks"].items():
        console.print(
            f"{_mark(d['ok'])} {check:<40} max abs {d['max_abs']:.3e}  max rel {d['max_rel']:.3e}  ({par['tolerance']})",
            highlight=False,
        )
    console.print(f"torch side: {par['torch']}", highlight=False)
