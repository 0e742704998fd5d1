"""`stamp export`, `stamp verify`, `stamp keys`: packs for vehicles."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors

console = Console()
keys_app = typer.Typer(
    help="Signing keys for packs (OpenSSF model signing, local elliptic-curve keys).", no_args_is_help=True
)


@clean_errors
def export(
    fit_dir: Path = typer.Argument(..., help="A `stamp fit-adapter` output folder (pair.safetensors + fit.json)."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Pack folder (default exports/packs/NAME); replaced atomically."
    ),
    name: Optional[str] = typer.Option(None, "--name", help="Pack name (default GROUP--AGENT)."),
    group: Optional[str] = typer.Option(
        None, "--group", help="Collaboration group the pack is for (default: the protocol)."
    ),
    fp16: bool = typer.Option(
        False, "--fp16", help="Add fp16-weight twins (checked: task metric within 0.005 of fp32)."
    ),
    int8: bool = typer.Option(
        False,
        "--int8",
        help="Add int8 twins: onnxruntime static quantization (QDQ, per-channel int8 "
        "weights) calibrated on real training-split features (checked: task metric within 0.01 of fp32).",
    ),
    calib_scenes: int = typer.Option(
        32, "--calib-scenes", help="Training scenes whose features calibrate the int8 twins."
    ),
    fmt: str = typer.Option("onnx", "--format", help="onnx, or triton to also lay out a Triton model repository."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help="Private key from `stamp keys generate`."),
    golden: int = typer.Option(2, help="Golden samples (test-split scenes) recorded for `stamp verify`."),
    task_scenes: int = typer.Option(
        50,
        help="Test scenes on which the fp16/int8 twins' task metric is compared (on 20, "
        "one or two boxes move a camera agent's AP by 0.01).",
    ),
    guard_member: List[Path] = typer.Option(
        [],
        "--guard-member",
        help="The fit folder of another member of the group "
        "(repeatable): the guard is calibrated on the group's messages (default: on the "
        "protocol model's and this pair's).",
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
) -> None:
    """Export a fitted adapter/reverter pair as a pack: two ONNX files, golden samples and a manifest."""
    from stamp_deploy.export.exporter import PACKS_ROOT, export_pack

    if fmt not in ("onnx", "triton"):
        raise ValueError(f"--format {fmt!r}: expected onnx or triton")
    m = export_pack(
        fit_dir,
        out,
        name=name,
        group=group,
        fp16=fp16,
        int8=int8,
        calib_scenes=calib_scenes,
        triton=fmt == "triton",
        sign_key=sign_key,
        golden_samples=golden,
        task_scenes=task_scenes,
        guard_members=guard_member,
        root=root,
        seed=seed,
        stage=lambda msg: console.print(f"[dim]{msg}...[/]"),
    )
    sizes = {k: e.size_bytes for k, e in m.models.items()}
    fp32 = sizes["adapter"] + sizes["reverter"]
    line = f"pack {m.name} -> {out or PACKS_ROOT / m.name}: adapter + reverter {fp32:,} bytes ({fp32 / 2**20:.3f} MiB)"
    if fp16:
        h = sizes["adapter.fp16"] + sizes["reverter.fp16"]
        line += f"; fp16 twins {h:,} bytes ({h / 2**20:.3f} MiB)"
        line += "; fp16 task-metric difference " + ", ".join(
            f"{k} {v:.4f}" for k, v in m.fp16["task_metric"]["abs_difference"].items()
        )
    if int8:
        q = sizes["adapter.int8"] + sizes["reverter.int8"]
        line += f"; int8 twins {q:,} bytes ({q / 2**20:.3f} MiB, {q / fp32:.2f}x fp32)"
        line += "; int8 task-metric difference " + ", ".join(
            f"{k} {v:.4f}" for k, v in m.int8["task_metric"]["abs_difference"].items()
        )
    console.print(line, highlight=False)


@keys_app.command("generate")
@clean_errors
def generate(
    out: Path = typer.Option(Path("keys"), "--out", help="Folder for NAME.pem (private) and NAME.pub."),
    name: str = typer.Option("stamp-signing", "--name", help="Key file name stem."),
) -> None:
    """Generate a P-256 signing key pair for `stamp export --sign-key` / `stamp verify --trust`."""
    from stamp_deploy.pack.signing import generate_keys

    priv, pub = generate_keys(out, name)
    console.print(f"wrote {priv} (private, keep it) and {pub} (give it to whoever verifies)")
