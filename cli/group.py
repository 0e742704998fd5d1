"""`stamp group ...`: collaboration groups and their admission decisions."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from .errors import clean_errors

app = typer.Typer(help="Collaboration groups: a protocol plus a membership rule.", no_args_is_help=True)
console = Console()


def resolve_members(groups_file: Path):
    """(GroupsFile, {group: {agent: (admitted, reasons, fit dir)}}) for every candidate."""
    from stamp_deploy.cfa.groups import admit, load_groups
    from stamp_deploy.zoo.registry import load_card

    gf = load_groups(groups_file)
    decisions = {}
    for rule in gf.rules:
        card = load_card(rule.protocol)
        if card.kind != "protocol":
            raise ValueError(f"{groups_file}: group {rule.name} names {rule.protocol!r}, which is not a zoo protocol")
        decisions[rule.name] = {}
        for agent, fit_dir in gf.candidates[rule.name].items():
            fit_json = fit_dir / "fit.json"
            if not fit_json.exists():
                raise FileNotFoundError(f"{groups_file}: group {rule.name}, candidate {agent}: {fit_json} does not exist")
            ok, reasons = admit(rule, json.loads(fit_json.read_text()), card.protocol)
            decisions[rule.name][agent] = (ok, reasons, fit_dir)
    return gf, decisions


@app.command()
@clean_errors
def admit(
    groups_file: Path = typer.Argument(..., help="Groups file (JSON)."),
    as_json: bool = typer.Option(False, "--json", help="Print the decisions as JSON."),
) -> None:
    """Decide every candidate's admission from its fit.json and say why; exit 1 if any is refused."""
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
