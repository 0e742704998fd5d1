"""`stamp bench trust`: what signing and verifying a wire message costs, per message, and the bytes it adds."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .report import write_json_report

console = Console()


@clean_errors
def trust(
    runs: int = typer.Option(200, help="Timed messages per measurement (median)."),
    first_runs: int = typer.Option(50, help="Timed first verifications (a credential not seen before)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the measurements as JSON."),
) -> None:
    """A message at the paper's protocol shape (1, 64, 64, 64) fp16: median sign time, verify time with the
    sender's credential cached and not, and the bytes the signature and credential add (targets < 1 ms, < 300 B)."""
    from stamp_deploy.runtime.trust_bench import trust_bench

    r = trust_bench(runs=runs, first_runs=first_runs)
    ms = r["ms"]
    console.print(
        f"message {r['shape']} {r['dtype']}: {r['message_bytes']:,} bytes, signed {r['signed_bytes']:,} "
        f"(+{r['bytes_added']} bytes: credential {r['credential_bytes']}, signature 64, envelope 7)",
        highlight=False,
        soft_wrap=True,
    )
    console.print(
        f"sign {ms['sign']:.3f} ms; verify {ms['verify']:.3f} ms with the credential cached, "
        f"{ms['first_verify']:.3f} ms for a new credential; accept (verify, decode, freshness, replay) "
        f"{ms['accept']:.3f} ms against the plain decode's {ms['decode']:.3f} ms; the guard (before the "
        f"revert) {ms['guard']:.3f} ms per message at the message's shape, in a frame of {r['guard_frame']} "
        f"members of as many models; on {r['cpu']}",
        highlight=False,
        soft_wrap=True,
    )
    for name, t in r["targets"].items():
        console.print(
            f"  {name}: {t['measured']} against < {t['target']}: {'met' if t['met'] else 'MISSED'}",
            highlight=False,
            soft_wrap=True,
        )
    write_json_report(json_out, r)


def register(app: typer.Typer) -> None:
    """Add ``trust`` to the ``stamp bench`` app."""
    app.command("trust")(trust)
