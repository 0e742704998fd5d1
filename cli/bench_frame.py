"""`stamp bench frame` and `stamp bench flood`: what one ego's frame costs at the paper's shapes, stage by stage, and
what a flood of messages in one frame costs the engine."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .report import RESULTS_HELP, write_json_report, write_results

console = Console()


@clean_errors
def frame(
    threads: int = typer.Option(2, help="Threads for onnxruntime (and the matrix-product rate)."),
    runs: int = typer.Option(10, help="Timed runs per stage (median)."),
    k: List[int] = typer.Option([1, 2, 4, 8], "--k", help="Numbers of messages the ego receives per frame."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw time per stage against K as a PNG."),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """The whole per-frame path of a vehicle: own adapter, encode and sign; for K signed messages from K members
    (in one group and in two) verify, decode, guard, pose correction, revert + warp, all in one `Engine.receive`; then the agent
    pack's fusion and decoder. Every stage's time, the total against 100 ms and against the compute floor, and the
    guard's time per message against the reverter's."""
    from stamp_deploy.export.frame import draw_frame, frame_bench

    if threads < 1 or runs < 1 or not k or min(k) < 1:
        raise ValueError(f"--threads, --runs and every --k must be >= 1, got {threads}, {runs}, {k}")
    r = frame_bench(
        threads=threads, runs=runs, ks=sorted(set(k)), progress=lambda msg: console.print(msg, highlight=False)
    )
    console.print(
        f"fp32 matrix product: {r['matmul_gflops_fp32']} GFLOP/s with {threads} threads; agent: {r['agent']}",
        highlight=False,
    )
    console.print(frame_markdown(r), highlight=False, soft_wrap=True)
    write_json_report(json_out, r)
    if plot:
        console.print(f"wrote {draw_frame(r, plot)}")
    write_results(results, "frame", frame_markdown(r))


def frame_markdown(r: dict) -> str:
    cols = (
        "adapter",
        "encode",
        "sign",
        "verify",
        "decode",
        "guard",
        "alignment",
        "reverter",
        "warp",
        "rest",
        "receive",
        "fuse_decode",
    )
    lines = [
        "| K | groups | " + " | ".join(cols) + " | total ms | floor ms | × floor | × 100 ms | guard / reverter "
        "per message | pose correction / reverter per message | accepted |",
        "|---:|---:|" + "---:|" * (len(cols) + 7),
    ]
    for f in r["frames"]:
        ms = f["ms"]
        lines.append(
            f"| {f['k']} | {f['groups']} | "
            + " | ".join(f"{ms[c]:.1f}" for c in cols)
            + f" | {f['total_ms']:.1f} | {f['floor_ms']:.1f} | {f['total_over_floor']:.2f} | "
            f"{f['total_over_frame']:.2f} | {f['guard_ms_per_message']:.1f} / {f['reverter_ms_per_message']:.1f}"
            f" = {f['guard_over_reverter']:.2f} | {f['alignment_ms_per_message']:.1f} / "
            f"{f['reverter_ms_per_message']:.1f} = {f['alignment_over_reverter']:.2f} | {f['accepted']} of {f['k']} |"
        )
    return "\n".join(lines)


@clean_errors
def flood(
    threads: int = typer.Option(2, help="Threads for onnxruntime."),
    one_sender: int = typer.Option(1000, help="Messages of one sender in case one-sender (distinct timestamps)."),
    two_models: int = typer.Option(160, help="Messages of as many senders of two models in case two-models."),
    timeout: int = typer.Option(600, help="Seconds a case may take (its child process is stopped after)."),
    guard_n: List[int] = typer.Option(
        [20, 80, 160], "--guard-n", help="Frame sizes (messages of two models) at which the guard alone is timed."
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """One frame flooded at the paper's shapes: `Engine.receive` on a frame of many messages of one sender, and on
    one of many senders of two models; its wall time and peak memory (each case in a fresh process), and what it
    accepted and refused; and the guard alone at growing frame sizes."""
    from stamp_deploy.export.flood import flood_bench

    if threads < 1 or one_sender < 1 or two_models < 1 or timeout < 1 or min(guard_n, default=1) < 1:
        raise ValueError(
            f"--threads, --one-sender, --two-models, --timeout and every --guard-n must be >= 1, got "
            f"{threads}, {one_sender}, {two_models}, {timeout}, {guard_n}"
        )
    r = flood_bench(
        threads=threads,
        one_sender=one_sender,
        two_models=two_models,
        timeout_s=timeout,
        guard_counts=sorted(set(guard_n)),
        progress=lambda msg: console.print(msg, highlight=False),
    )
    console.print(flood_markdown(r), highlight=False, soft_wrap=True)
    write_json_report(json_out, r)
    write_results(results, "flood", flood_markdown(r))


def flood_markdown(r: dict) -> str:
    lines = [
        "| frame | messages | receive s | peak memory MiB (above the frame's messages) | accepted | refused |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for c in r["cases"]:
        if c.get("finished"):
            refused = (
                ", ".join(f"{n} {why}" for why, n in sorted(c["refused"].items(), key=lambda kv: -kv[1])) or "none"
            )
            lines.append(
                f"| {c['name']} | {c['messages']} | {c['receive_s']:.3f} | {c['peak_mib']:.0f} | "
                f"{c['accepted']} | {refused} |"
            )
        else:
            lines.append(
                f"| {c['name']} | {c['messages']} | did not finish ({c['why']}) | ≥ {c['peak_mib']:.0f} | — | — |"
            )
    if r.get("guard_alone"):
        lines += [
            "",
            "| guard alone: messages of two models in one frame | "
            + " | ".join(str(g["messages"]) for g in r["guard_alone"])
            + " |",
            "|---|" + "---:|" * len(r["guard_alone"]),
            "| s | " + " | ".join(f"{g['s']:.3f}" for g in r["guard_alone"]) + " |",
        ]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add ``frame`` and ``flood`` to the ``stamp bench`` app."""
    app.command("frame")(frame)
    app.command("flood")(flood)
