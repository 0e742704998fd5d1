"""`stamp bench frame`: one ego's per-frame path at the paper's shapes, stage by stage, against the compute floor."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .report import RESULTS_HELP, write_json_report, write_results

console = Console()


@clean_errors
def frame(threads: int = typer.Option(2, help="Threads for onnxruntime (and the matrix-product rate)."),
          runs: int = typer.Option(10, help="Timed runs per stage (median)."),
          k: List[int] = typer.Option([1, 2, 4, 8], "--k", help="Numbers of neighbours whose messages the ego receives."),
          json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
          plot: Optional[Path] = typer.Option(None, "--plot", help="Draw time per stage against K as a PNG."),
          results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP)) -> None:
    """The per-frame path through the engine: own adapter, encode, decode, revert + warp (one graph per group),
    for K neighbours in one group and in two; every stage's time and the total over the compute floor."""
    from stamp_deploy.export.frame import draw_frame, frame_bench

    if threads < 1 or runs < 1 or not k or min(k) < 1:
        raise ValueError(f"--threads, --runs and every --k must be >= 1, got {threads}, {runs}, {k}")
    r = frame_bench(threads=threads, runs=runs, ks=sorted(set(k)), progress=lambda msg: console.print(msg, highlight=False))
    console.print(f"fp32 matrix product: {r['matmul_gflops_fp32']} GFLOP/s with {threads} threads; {r['fuse_decode']}",
                  highlight=False)
    console.print(_markdown(r), highlight=False, soft_wrap=True)
    write_json_report(json_out, r)
    if plot:
        console.print(f"wrote {draw_frame(r, plot)}")
    write_results(results, "frame", _markdown(r))


def _markdown(r: dict) -> str:
    lines = ["| K | groups | adapter | encode | decode | reverter | warp | receive_many | total ms | floor ms | × floor | warp share |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for f in r["frames"]:
        ms = f["ms"]
        lines.append(f"| {f['k']} | {f['groups']} | {ms['adapter']} | {ms['encode']} | {ms['decode']} | {ms['reverter']} | "
                     f"{ms['warp']} | {ms['receive_many']} | {f['total_ms']} | {f['floor_ms']} | {f['total_over_floor']} | "
                     f"{f['warp_share']:.1%} |")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add ``frame`` to the ``stamp bench`` app."""
    app.command("frame")(frame)
