"""`stamp bench ...`: measurements written as JSON (targets are checked as ratios within one run)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .report import RESULTS_HELP, int8_metric_changes, write_results
from .report import write_json_report as _write

app = typer.Typer(help="Benchmarks: sizes and speeds, written as JSON.", no_args_is_help=True)
console = Console()


@app.command("pack")
@clean_errors
def pack(
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
    hidden: int = typer.Option(64, help="Adapter/reverter hidden width."),
    blocks: int = typer.Option(3, help="Feature-pattern blocks."),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """Pack size at the paper's shapes (local 256x64x64, protocol 64x128x128): both ONNX files, fp32 and fp16."""
    from stamp_deploy.export.bench import pack_size

    r = pack_size(hidden=hidden, blocks=blocks)
    t = r["total"]
    console.print(
        f"pair {r['pair_parameters']['total']:,} parameters; adapter + reverter ONNX: fp32 {t['fp32_bytes']:,} B "
        f"({t['fp32_MiB']:.4f} MiB, {t['fp32_over_raw_weights']:.4f}x the raw fp32 weights), "
        f"fp16 {t['fp16_bytes']:,} B ({t['fp16_MiB']:.4f} MiB, {t['fp16_over_fp32']:.3f}x fp32)",
        highlight=False,
    )
    _write(json_out, r)
    write_results(
        results,
        "pack-size",
        "\n".join(
            [
                "| pair at the paper's shapes | value |",
                "|---|---:|",
                f"| parameters | {r['pair_parameters']['total']:,} |",
                f"| adapter.onnx + reverter.onnx | {t['fp32_bytes']:,} bytes ({t['fp32_MiB']:.3f} MiB; "
                f"{t['fp32_over_raw_weights']:.3f}× the raw fp32 weights) |",
                f"| fp16 twins | {t['fp16_bytes']:,} bytes ({t['fp16_MiB']:.3f} MiB; {t['fp16_over_fp32']:.3f}× fp32) |",
            ]
        ),
    )


@app.command("serve")
@clean_errors
def serve_load(
    pack_dir: Path = typer.Argument(..., help="Pack to serve."),
    clients: List[int] = typer.Option([1, 4], "--clients", help="Concurrent clients (repeat for several runs)."),
    protocols: List[str] = typer.Option(["http", "grpc"], "--protocol", help="http (REST) or grpc (repeat for both)."),
    seconds: float = typer.Option(10.0, help="How long the clients of each run keep sending."),
    server_threads: int = typer.Option(1, help="onnxruntime threads of the server (and of the in-process call)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
) -> None:
    """Load test: `stamp serve PACK` in its own process, stock tritonclient.http and tritonclient.grpc clients from
    this one; throughput and p50/p99 per protocol and client count, round trip against the in-process call."""
    from stamp_deploy.runtime.loadtest import PROTOCOLS, serve_bench

    if any(c < 1 for c in clients) or seconds <= 0:
        raise ValueError(f"--clients must be >= 1 and --seconds > 0, got {clients} and {seconds}")
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise ValueError(f"--protocol {bad[0]!r}: expected one of {', '.join(PROTOCOLS)}")
    try:
        for p in protocols:
            __import__(f"tritonclient.{p}")
    except ImportError:
        raise ValueError("stamp bench serve needs tritonclient: pip install 'tritonclient[http,grpc]'") from None
    r = serve_bench(
        pack_dir,
        clients=tuple(clients),
        protocols=tuple(dict.fromkeys(protocols)),
        seconds=seconds,
        server_threads=server_threads,
    )
    console.print(f"in-process Engine.run: {r['in_process_ms']} ms ({server_threads} thread(s))", highlight=False)
    for run in r["runs"]:
        console.print(
            f"{run['protocol']:4} {run['clients']} client(s): {run['requests']} requests in {run['seconds']} s "
            f"({run['throughput_per_s']}/s), {run['errors']} errors; latency ms {run['latency_ms']}; server RSS MiB "
            f"{run['server_rss_mib']}",
            highlight=False,
        )
    for protocol, t in r["round_trip"].items():
        console.print(
            f"{protocol} round trip p50 {t['p50_ms']} ms = {t['over_in_process']}x in-process "
            f"(goal <= {t['goal_ms']} ms: {'met' if t['within_goal'] else 'missed'})",
            highlight=False,
        )
    _write(json_out, r)
    if any(run["errors"] for run in r["runs"]):
        raise typer.Exit(1)


@app.command("runtime")
@clean_errors
def runtime(
    pack_dir: Optional[Path] = typer.Option(
        None, "--pack", help="A pack for memory per pack, load time and HTTP round trip."
    ),
    threads: int = typer.Option(2, help="Threads for onnxruntime and torch."),
    runs: int = typer.Option(10, help="Timed runs per measurement (median)."),
    packs: int = typer.Option(32, help="Packs loaded for the memory and load-time measurement."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """Adapter/reverter latency at the paper's shapes: onnxruntime vs torch eager vs the compute floor, fp16 vs fp32;
    memory per loaded pack, load time of many packs, HTTP round trip vs in-process."""
    from stamp_deploy.export.bench import runtime_bench

    r = runtime_bench(pack_dir, threads=threads, runs=runs, packs=packs)
    console.print(f"fp32 matrix product: {r['matmul_gflops_fp32']} GFLOP/s with {threads} threads", highlight=False)
    for role, m in r["models"].items():
        console.print(
            f"{role} {m['input']}: {m['gflop']} GFLOP, floor {m['floor_ms']} ms; onnxruntime {m['onnxruntime_fp32_ms']} ms "
            f"({m['onnxruntime_over_floor']}x floor; as exported, before the rewrites: {m['onnxruntime_exported_ms']} ms, "
            f"{m['exported_over_floor']}x), fp16 weights {m['onnxruntime_fp16_weights_ms']} ms, torch eager "
            f"{m['torch_eager_ms']} ms ({m['torch_over_onnxruntime']}x onnxruntime)",
            highlight=False,
        )
    if "packs" in r:
        p = r["packs"]
        console.print(
            f"{p['loaded']} packs loaded in {p['load_s_total']} s; resident memory per additional pack "
            f"{p['rss_mib_per_additional_pack_loaded']} MiB loaded, {p['rss_mib_per_additional_pack_after_runs']} MiB after a run each; "
            f"in-process {p['in_process_ms']} ms, HTTP round trip {p['http_round_trip_ms']} ms",
            highlight=False,
        )
    _write(json_out, r)
    write_results(results, "runtime", _runtime_markdown(r, threads))


@app.command("int8")
@clean_errors
def int8(
    pack_dir: Optional[Path] = typer.Option(
        None,
        "--pack",
        help="A pack exported with --int8: its own models on real input, and the task metrics recorded at export.",
    ),
    threads: int = typer.Option(2, help="onnxruntime threads."),
    runs: int = typer.Option(20, help="Timed runs per measurement (median)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
) -> None:
    """int8 twins against fp32 in the same run: bytes and onnxruntime latency of adapter and reverter at the paper's
    shapes (and of a pack's own models with --pack)."""
    from stamp_deploy.export.quantize import int8_bench

    r = int8_bench(pack_dir, threads=threads, runs=runs)
    console.print(f"VNNI: {r['vnni']}, {threads} threads, median of {runs} runs", highlight=False)
    blocks = [("paper shapes", r["paper_shapes"])] + ([("pack", r["pack"]["models"])] if "pack" in r else [])
    for title, models in blocks:
        for role, m in models.items():
            console.print(
                f"{title} {role} {m['input']}: fp32 {m['fp32_bytes']:,} B {m['fp32_ms']} ms; int8 {m['int8_bytes']:,} B "
                f"({m['int8_over_fp32_bytes']}x) {m['int8_ms']} ms ({m['int8_speedup']}x faster)",
                highlight=False,
            )
    if "pack" in r:
        t = r["pack"]["task_metric"]
        console.print(
            f"task metric on {t['scenes']} test scenes, fp32 -> int8: " + int8_metric_changes(t), highlight=False
        )
    _write(json_out, r)


@app.command("bandwidth")
@clean_errors
def bandwidth(
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the table as JSON."),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Write the curve (task metric vs bytes per message) as PNG."
    ),
    samples: int = typer.Option(50, help="Test scenes (the first N; 200 take about four times as long)."),
    budget_kb: List[float] = typer.Option(
        [250.0, 125.0, 62.5],
        "--budget-kb",
        help="Budgets per message at the paper's 64x128x128 protocol, KB of 1000 bytes "
        "(scaled by the cell-count ratio at the zoo's shape).",
    ),
    noise: float = typer.Option(0.0, "--noise", help="Pose-noise sigma."),
    fits: Path = typer.Option(Path("exports/fits"), "--fits", help="Fits root: FITS/PROTOCOL/AGENT/fit.json."),
    packs: Path = typer.Option(
        Path("exports/packs"), "--packs", help="Packs folder (GROUP--AGENT, exported when missing)."
    ),
    compressed: str = typer.Option(
        "protocol-c16", "--compressed", help="Compressed-protocol zoo entry to compare ('' for none)."
    ),
    agents: List[str] = typer.Option(
        [],
        "--agent",
        help="Agents (zoo names or package.module:factory; default: every zoo "
        "agent with pairs for the zoo and the compressed protocol).",
    ),
    int8_packs: Optional[Path] = typer.Option(
        None,
        "--int8-packs",
        help="Also rows through the int8 twins of the zoo "
        "protocol's packs, kept in this folder (exported with --int8 when missing).",
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
) -> None:
    """Task metric of every agent in the heterogeneous evaluation against bytes per message: fp32, fp16, int8, sparse
    codecs under byte budgets and the compressed protocol, STAMP through the runtime engines and real wire messages."""
    from rich.table import Table

    from stamp_deploy.evaluate.bandwidth import bandwidth_bench, bandwidth_plot, default_rows

    from .progress import progress_bar

    if samples < 1:
        raise ValueError(f"--samples must be >= 1, got {samples}")
    if any(not b > 0 for b in budget_kb):
        raise ValueError(f"--budget-kb must be positive, got {budget_kb}")
    rows = default_rows(sorted(set(budget_kb), reverse=True), compressed or None, int8_packs=int8_packs is not None)
    with progress_bar("bandwidth evaluation", samples) as advance:
        r = bandwidth_bench(
            scenes=samples,
            rows=rows,
            sigma=noise,
            fits_root=fits,
            packs_root=packs,
            int8_packs_root=int8_packs,
            agents=agents or None,
            root=root,
            seed=seed,
            progress=advance,
            say=lambda m: console.print(m, highlight=False),
        )
    names = r["agents"]
    table = Table(
        title=f"STAMP through the runtime on {r['scenes']} {r['split']} scenes, pose noise {r['sigma']}: "
        f"task metric (change vs {r['reference']}) against bytes per message"
    )
    for col in ("encoding", "sent as", "cells", "bytes (zoo 64x64)", "bytes (paper 128x128)"):
        table.add_column(col, justify="left" if col in ("encoding", "sent as") else "right")
    for n in names:
        table.add_column(f"{n.split('-')[0]} {r['main_metrics'][n]}", justify="right")
    table.add_column(f"|change| <= {r['tolerance']}")
    table.add_column("worst change", justify="right")
    for row in r["rows"]:
        if row["protocol"] is None:
            table.add_row(row["label"], "-", "-", "0", "0", *[f"{row['metrics'][n]:.3f}" for n in names], "", "")
            continue
        table.add_row(
            row["label"],
            ", ".join(row["chosen"]),
            f"{100 * row['density_mean']:.1f} %",
            f"{row['bytes_zoo_mean']:,.0f}",
            f"{row['bytes_paper_mean']:,.0f}",
            *[f"{row['metrics'][n]:.3f} ({row['delta_vs_fp32'][n]:+.3f})" for n in names],
            "yes" if row["within_tolerance"] else f"no ({row['max_abs_delta']:.3f})",
            f"{row['worst_change']:+.3f}",
        )
    console.print(table)
    console.print(
        f"smallest message within {r['tolerance']} of fp32 for every agent: {r['smallest_within_tolerance'] or 'none'}; "
        f"smallest that costs no agent more than {r['tolerance']}: {r['smallest_without_loss'] or 'none'}",
        highlight=False,
    )
    _write(json_out, r)
    if plot:
        bandwidth_plot(r, plot)
        console.print(f"wrote {plot}")


def _runtime_markdown(r: dict, threads: int) -> str:
    lines = [
        f"| model at the paper's shapes ({threads} threads, fp32 matrix product {r['matmul_gflops_fp32']} GFLOP/s) | GFLOP "
        "| floor ms | onnxruntime as exported ms | × floor | onnxruntime, pack graph ms | × floor | fp16 weights ms "
        "| torch eager ms | torch / onnxruntime |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for role, m in r["models"].items():
        lines.append(
            f"| {role} {m['input']} | {m['gflop']} | {m['floor_ms']} | {m['onnxruntime_exported_ms']} | {m['exported_over_floor']} "
            f"| {m['onnxruntime_fp32_ms']} | {m['onnxruntime_over_floor']} "
            f"| {m['onnxruntime_fp16_weights_ms']} | {m['torch_eager_ms']} | {m['torch_over_onnxruntime']} |"
        )
    ops = list(dict.fromkeys(op for m in r["models"].values() for op in m["profile"]))
    lines += [
        "",
        "| where the pack graph's time goes (onnxruntime profiler, per operator type) | "
        + " | ".join(f"{role} ms (share)" for role in r["models"])
        + " |",
        "|---|" + "---:|" * len(r["models"]),
    ]
    for op in ops:
        cells = [
            f"{m['profile'][op]['ms']} ({m['profile'][op]['share']:.1%})" if op in m["profile"] else "—"
            for m in r["models"].values()
        ]
        lines.append(f"| {op} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
