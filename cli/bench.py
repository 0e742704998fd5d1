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


def _write(json_out: Optional[Path], r: dict) -> None:
    if json_out:
        write_json(json_out, r)
        console.print(f"wrote {json_out}")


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
    _write(json_out, r)


@app.command("serve")
@clean_errors
def serve_load(pack_dir: Path = typer.Argument(..., help="Pack to serve."),
               clients: int = typer.Option(4, help="Concurrent KServe v2 clients."),
               seconds: float = typer.Option(20.0, help="How long the clients keep sending."),
               server_threads: int = typer.Option(1, help="onnxruntime threads of the server."),
               json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON.")) -> None:
    """Load test: `stamp serve PACK` in its own process, concurrent tritonclient.http clients from this one."""
    try:
        import tritonclient.http  # noqa: F401
    except ImportError:
        raise ValueError("stamp bench serve needs tritonclient: pip install 'tritonclient[http]'") from None
    from stamp_deploy.runtime.loadtest import load_test

    if clients < 1 or seconds <= 0:
        raise ValueError(f"--clients must be >= 1 and --seconds > 0, got {clients} and {seconds}")
    r = load_test(pack_dir, clients=clients, seconds=seconds, server_threads=server_threads)
    console.print(f"{r['requests']} requests from {r['clients']} clients in {r['seconds']} s ({r['throughput_per_s']}/s), "
                  f"{r['errors']} errors; latency ms {r['latency_ms']}; server RSS MiB {r['server_rss_mib']}", highlight=False)
    _write(json_out, r)
    if r["errors"]:
        raise typer.Exit(1)


@app.command("runtime")
@clean_errors
def runtime(pack_dir: Optional[Path] = typer.Option(None, "--pack", help="A pack for memory per pack, load time and HTTP round trip."),
            threads: int = typer.Option(2, help="Threads for onnxruntime and torch."),
            runs: int = typer.Option(10, help="Timed runs per measurement (median)."),
            packs: int = typer.Option(32, help="Packs loaded for the memory and load-time measurement."),
            json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON.")) -> None:
    """Adapter/reverter latency at the paper's shapes: onnxruntime vs torch eager vs the compute floor, fp16 vs fp32;
    memory per loaded pack, load time of many packs, HTTP round trip vs in-process."""
    from stamp_deploy.export.bench import runtime_bench

    r = runtime_bench(pack_dir, threads=threads, runs=runs, packs=packs)
    console.print(f"fp32 matrix product: {r['matmul_gflops_fp32']} GFLOP/s with {threads} threads", highlight=False)
    for role, m in r["models"].items():
        console.print(f"{role} {m['input']}: {m['gflop']} GFLOP, floor {m['floor_ms']} ms; onnxruntime {m['onnxruntime_fp32_ms']} ms "
                      f"({m['onnxruntime_over_floor']}x floor), fp16 weights {m['onnxruntime_fp16_weights_ms']} ms, torch eager "
                      f"{m['torch_eager_ms']} ms ({m['torch_over_onnxruntime']}x onnxruntime)", highlight=False)
    if "packs" in r:
        p = r["packs"]
        console.print(f"{p['loaded']} packs loaded in {p['load_s_total']} s; resident memory per additional pack "
                      f"{p['rss_mib_per_additional_pack_loaded']} MiB loaded, {p['rss_mib_per_additional_pack_after_runs']} MiB after a run each; "
                      f"in-process {p['in_process_ms']} ms, HTTP round trip {p['http_round_trip_ms']} ms", highlight=False)
    _write(json_out, r)
