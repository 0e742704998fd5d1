"""`stamp export`, `stamp verify`, `stamp keys`: packs for vehicles."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors

console = Console()
keys_app = typer.Typer(help="Signing keys for packs (OpenSSF model signing, local elliptic-curve keys).", no_args_is_help=True)


@clean_errors
def export(
    fit_dir: Path = typer.Argument(..., help="A `stamp fit-adapter` output folder (pair.safetensors + fit.json)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Pack folder (default exports/packs/NAME); replaced atomically."),
    name: Optional[str] = typer.Option(None, "--name", help="Pack name (default GROUP--AGENT)."),
    group: Optional[str] = typer.Option(None, "--group", help="Collaboration group the pack is for (default: the protocol)."),
    fp16: bool = typer.Option(False, "--fp16", help="Add fp16-weight twins (checked: task metric within 0.005 of fp32)."),
    int8: bool = typer.Option(False, "--int8", help="Add int8 twins: onnxruntime static quantization (QDQ, per-channel int8 "
                              "weights) calibrated on real training-split features (checked: task metric within 0.01 of fp32)."),
    calib_scenes: int = typer.Option(32, "--calib-scenes", help="Training scenes whose features calibrate the int8 twins."),
    fmt: str = typer.Option("onnx", "--format", help="onnx, or triton to also lay out a Triton model repository."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help="Private key from `stamp keys generate`."),
    golden: int = typer.Option(2, help="Golden samples (test-split scenes) recorded for `stamp verify`."),
    task_scenes: int = typer.Option(50, help="Test scenes on which the fp16/int8 twins' task metric is compared (on 20, "
                                    "one or two boxes move a camera agent's AP by 0.01)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
) -> None:
    """Export a fitted adapter/reverter pair as a pack: two ONNX files, golden samples and a manifest."""
    from stamp_deploy.export.exporter import PACKS_ROOT, export_pack

    if fmt not in ("onnx", "triton"):
        raise ValueError(f"--format {fmt!r}: expected onnx or triton")
    m = export_pack(fit_dir, out, name=name, group=group, fp16=fp16, int8=int8, calib_scenes=calib_scenes,
                    triton=fmt == "triton", sign_key=sign_key,
                    golden_samples=golden, task_scenes=task_scenes, root=root, seed=seed,
                    stage=lambda msg: console.print(f"[dim]{msg}...[/]"))
    sizes = {k: e.size_bytes for k, e in m.models.items()}
    fp32 = sizes["adapter"] + sizes["reverter"]
    line = f"pack {m.name} -> {out or PACKS_ROOT / m.name}: adapter + reverter {fp32:,} bytes ({fp32 / 2**20:.3f} MiB)"
    if fp16:
        h = sizes["adapter.fp16"] + sizes["reverter.fp16"]
        line += f"; fp16 twins {h:,} bytes ({h / 2**20:.3f} MiB)"
        line += "; fp16 task-metric difference " + ", ".join(f"{k} {v:.4f}" for k, v in m.fp16["task_metric"]["abs_difference"].items())
    if int8:
        q = sizes["adapter.int8"] + sizes["reverter.int8"]
        line += f"; int8 twins {q:,} bytes ({q / 2**20:.3f} MiB, {q / fp32:.2f}x fp32)"
        line += "; int8 task-metric difference " + ", ".join(f"{k} {v:.4f}" for k, v in m.int8["task_metric"]["abs_difference"].items())
    console.print(line, highlight=False)


@clean_errors
def verify(
    pack_dir: Path = typer.Argument(..., help="Pack folder."),
    trust: Optional[Path] = typer.Option(None, "--trust", help="Public key the pack must be signed with."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
    task_scenes: int = typer.Option(50, "--task-scenes", help="Test scenes for the int8 twins' task metric (measured now)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root (for the int8 task metric)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (for the int8 task metric)."),
) -> None:
    """Check a pack's integrity (digests, files, ONNX graphs vs manifest, signature) and torch/ONNX parity.

    int8 twins are judged by the downstream task metric (within 0.01 of the fp32 models, measured now on
    test scenes); their elementwise differences are reported too.

    Works on group packs (`stamp export`) and agent packs (`stamp export-agent`)."""
    from stamp_deploy.pack.integrity import check_pack
    from stamp_deploy.pack.manifest import PackError, pack_kind

    try:
        kind = pack_kind(pack_dir)
    except PackError:
        kind = "pair"  # check_pack reports what is wrong with the manifest
    if kind == "agent":
        from .agent_pack import verify_agent

        return verify_agent(pack_dir, trust, as_json)

    manifest, problems = check_pack(pack_dir, trust)
    report: dict = {"pack": str(pack_dir), "integrity": {"ok": not problems, "problems": problems}}
    if manifest is not None and not problems:
        from stamp_deploy.export.parity import parity_report

        report["parity"] = parity_report(pack_dir, manifest)
        if manifest.fp16:
            report["fp16_task_metric"] = manifest.fp16["task_metric"]
        if "adapter.int8" in manifest.models:
            from stamp_deploy.export.parity import int8_task_report

            report["int8_task_metric"] = int8_task_report(pack_dir, manifest, scenes=task_scenes, root=root, seed=seed)
        report["signed"] = trust is not None
    ok = not problems and report.get("parity", {}).get("ok", False) and report.get("int8_task_metric", {}).get("ok", True)

    def details() -> None:
        console.print(f"[green]integrity ok[/]: {len(manifest.files)} files, digests match, no external data, default domain only, "
                      f"graphs match the manifest" + (f", signature by {trust.name} valid" if trust else ""), highlight=False)
        for key, r in report["parity"]["models"].items():
            for check, d in r["checks"].items():
                mark = "[dim]info[/]" if d["ok"] is None else "[green]ok[/]" if d["ok"] else "[red]FAIL[/]"
                console.print(f"{mark} {key:<14} {check:<32} max abs {d['max_abs']:.3e}  max rel {d['max_rel']:.3e}  "
                              f"({r['tolerance']})", highlight=False)
        if manifest.fp16:
            console.print("fp16 task metric difference (recorded at export): " + ", ".join(
                f"{k} {v:.4f}" for k, v in manifest.fp16["task_metric"]["abs_difference"].items()), highlight=False)
        if "int8_task_metric" in report:
            t = report["int8_task_metric"]
            mark = "[green]ok[/]" if t["ok"] else "[red]FAIL[/]"
            console.print(f"{mark} int8 task metric on {t['scenes']} test scenes, fp32 -> int8 (within {t['tolerance']}): "
                          + int8_metric_changes(t), highlight=False)

    finish_report(report, problems, ok, as_json, details)


def int8_metric_changes(t: dict) -> str:
    """``protocol METRIC a -> b; local METRIC c -> d``: the fp32 -> int8 task metrics of a task comparison ``t``."""
    return "; ".join(f"{side.split('_')[0]} {k} {t['fp32'][side][k]:.4f} -> {t['int8'][side][k]:.4f}"
                     for side in ("protocol_metric_on_adapted", "local_metric_on_reverted") for k in t["fp32"][side])


def finish_report(report: dict, problems: list[str], ok: bool, as_json: bool, details) -> None:
    """End of `stamp verify`: the report as JSON, or its problems (and ``details()`` when there are none); exit 0 or 1."""
    report["ok"] = ok
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        for p in problems:
            console.print(f"[red]FAIL[/] {p}", highlight=False)
        if not problems:
            details()
    raise typer.Exit(0 if ok else 1)


@keys_app.command("generate")
@clean_errors
def generate(out: Path = typer.Option(Path("keys"), "--out", help="Folder for NAME.pem (private) and NAME.pub."),
             name: str = typer.Option("stamp-signing", "--name", help="Key file name stem.")) -> None:
    """Generate a P-256 signing key pair for `stamp export --sign-key` / `stamp verify --trust`."""
    from stamp_deploy.pack.signing import generate_keys

    priv, pub = generate_keys(out, name)
    console.print(f"wrote {priv} (private, keep it) and {pub} (give it to whoever verifies)")
