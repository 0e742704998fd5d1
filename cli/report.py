"""What several commands print the same way: JSON outputs, int8 task-metric changes."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from rich.console import Console

from stamp_deploy.atomic import write_json

console = Console()


def write_json_report(json_out: Optional[Path], r: dict) -> None:
    """Write ``r`` to ``json_out`` (atomically) when one was given, and say so."""
    if json_out:
        write_json(json_out, r)
        console.print(f"wrote {json_out}")


def int8_metric_changes(t: dict) -> str:
    """``protocol METRIC a -> b; local METRIC c -> d``: the fp32 -> int8 task metrics of a task comparison ``t``."""
    return "; ".join(
        f"{side.split('_')[0]} {k} {t['fp32'][side][k]:.4f} -> {t['int8'][side][k]:.4f}"
        for side in ("protocol_metric_on_adapted", "local_metric_on_reverted")
        for k in t["fp32"][side]
    )


RESULTS_HELP = (
    "Also write the table into this results file (its own section, with the command and date; e.g. docs/results.md)."
)


def write_results(results: Optional[Path], section: str, markdown: str) -> None:
    """Replace section ``section`` of the results file ``results`` (when given) by ``markdown``, stamped with the
    command line that made it, today's date and this machine's CPU."""
    if results:
        import shlex
        import sys

        from stamp_deploy.results import update_section

        update_section(results, section, markdown.strip() + "\n", command=shlex.join(["stamp", *sys.argv[1:]]))
        console.print(f"wrote section {section} of {results}", highlight=False)
