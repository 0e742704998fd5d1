"""`stamp group ...`: collaboration groups and their admission decisions."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from .errors import clean_errors

app = typer.Typer(help="Collaboration groups: a protocol plus a membership rule.", no_args_is_help=True)
console = Console()


@app.command()
@clean_errors
def admit(
    groups_file: Path = typer.Argument(..., help="Groups file (JSON)."),
    as_json: bool = typer.Option(False, "--json", help="Print the decisions as JSON."),
) -> None:
    """Decide every candidate's admission from its fit.json and say why; exit 1 if any is refused."""
    from stamp_deploy.cfa.groups import resolve_members

    _, decisions = resolve_members(groups_file)
    refused = 0
    if as_json:
        typer.echo(json.dumps({g: {a: {"admitted": ok, "reasons": r} for a, (ok, r, _) in d.items()} for g, d in decisions.items()}, indent=2))
    for g, d in decisions.items():
        for a, (ok, reasons, _) in d.items():
            refused += not ok
            if not as_json:
                console.print(f"[bold]{g}[/] <- {a}: " + ("[green]admitted[/]" if ok else "[red]refused[/]"))
                for r in reasons:
                    console.print(f"    {r}", highlight=False)
    raise typer.Exit(1 if refused else 0)
