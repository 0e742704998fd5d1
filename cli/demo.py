"""`stamp demo`: fit, export, verify, serve and evaluate on the embedded world (see stamp_deploy.demo)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .progress import progress_bar

console = Console()


@clean_errors
def demo(
    out: Path = typer.Option(
        Path("exports") / "demo", "--out", help="Folder for the demo's fits, packs, table and figure."
    ),
    train_samples: int = typer.Option(
        32, help="Paired training scenes per pair (quick; `stamp fit-adapter` uses 100)."
    ),
    epochs: int = typer.Option(3, help="Epochs per pair (quick; the paper's recipe is 5)."),
    test_samples: int = typer.Option(40, help="Test scenes of the heterogeneous evaluation."),
    noise: List[float] = typer.Option([0.0, 0.4], "--noise", help="Pose-noise sigma(s)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    guard_scenes: Optional[int] = typer.Option(
        None,
        "--guard-scenes",
        min=1,
        help="Validation scenes each pack's guard is calibrated on (default: as `stamp export` calibrates it).",
    ),
) -> None:
    """The whole product in minutes: fit four pairs, export and verify packs, serve one, evaluate through onnxruntime."""
    from stamp_deploy.demo import run_demo

    summary = run_demo(
        out,
        train_samples=train_samples,
        epochs=epochs,
        test_samples=test_samples,
        sigmas=tuple(noise),
        root=root,
        **({} if guard_scenes is None else {"guard_scenes": guard_scenes}),
        say=lambda m: console.print(m, highlight=False, soft_wrap=True),
        stage=progress_bar,
    )
    console.print(summary["table"])
    w = summary["wall_s"]
    console.print(
        f"wrote {out / 'hetero.md'}, {out / 'alignment.png'} and {out / 'demo.json'}; "
        f"{w['total']:.0f} s (fit {w['fit']:.0f}, export+verify {w['export_verify']:.0f}, evaluation {w['evaluate']:.0f})",
        highlight=False,
        soft_wrap=True,
    )
