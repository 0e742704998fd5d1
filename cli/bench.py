"""`stamp bench ...`: measurements written as JSON (targets are checked as ratios within one run)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from stamp_deploy.atomic import write_json

from .errors import clean_errors

app = typer.Typer(help="Benchmarks: sizes and speeds, written as JSON.", no_args_is_help=True)
console = Console()


@app.command("pack")
@clean_errors
def pack(json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
         hidden: int = typer.Option(64, help="Adapter/reverter hidden width."),
         blocks: int = typer.Option(3, help="Feature-pattern blocks.")) -> None:
    """Pack size at the paper's shapes (local 256x64x64, protocol 64x128x128): both ONNX files, fp32 and fp16."""
    from stamp_deploy.export.bench import pack_size

    r = pack_size(hidden=hidden, blocks=blocks)
    t = r["total"]
    console.print(f"pair {r['pair_parameters']['total']:,} parameters; adapter + reverter ONNX: fp32 {t['fp32_bytes']:,} B "
                  f"({t['fp32_MiB']:.4f} MiB, {t['fp32_over_raw_weights']:.4f}x the raw fp32 weights), "
                  f"fp16 {t['fp16_bytes']:,} B ({t['fp16_MiB']:.4f} MiB, {t['fp16_over_fp32']:.3f}x fp32)", highlight=False)
    if json_out:
        write_json(json_out, r)
        console.print(f"wrote {json_out}")
