"""`stamp schemas`: the JSON Schemas of stamp's files (manifests, zoo cards, fit.json), for tools outside Python."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from .errors import clean_errors

console = Console()


@clean_errors
def schemas(
    out: Path = typer.Option(Path("docs/schemas"), "--out", help="Folder for the *.schema.json files."),
) -> None:
    """Write the JSON Schema of every file stamp validates (generated from the pydantic models that validate them)."""
    from stamp_deploy.schemas import write_schemas

    for path in write_schemas(out):
        console.print(f"wrote {path}", highlight=False)
