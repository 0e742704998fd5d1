"""Rich progress bars for long jobs."""

from __future__ import annotations

import time
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


@contextmanager
def progress_bar(description: str, total: int):
    """Yields ``advance(n=1, info=None)``; ``info`` (e.g. the current losses) is shown after the bar.

    Without a terminal (a log file, CI) a live bar would only appear at the end,
    so a plain line is printed every 10 % instead.
    """
    console = Console(stderr=True)
    if not console.is_terminal:
        with _log_lines(console, description, total) as advance:
            yield advance
        return
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        transient=False,
    ) as prog:
        task = prog.add_task(description, total=total, info="")

        def advance(n: int = 1, info: str | None = None) -> None:
            if info is None:
                prog.advance(task, n)
            else:
                prog.update(task, advance=n, info=info)

        yield advance


@contextmanager
def _log_lines(console: Console, description: str, total: int):
    state = {"done": 0, "next": 0.1, "info": ""}
    t0 = time.perf_counter()

    def advance(n: int = 1, info: str | None = None) -> None:
        state["done"] += n
        state["info"] = info if info is not None else state["info"]
        frac = state["done"] / max(total, 1)
        if frac >= state["next"] or state["done"] == total:
            state["next"] = (int(frac * 10) + 1) / 10
            console.print(
                f"{description}: {state['done']}/{total} ({frac:.0%}) {time.perf_counter() - t0:.0f} s {state['info']}",
                highlight=False,
                soft_wrap=True,
            )

    yield advance


def format_losses(parts: dict) -> str:
    return " ".join(f"{k} {v:.3f}" for k, v in parts.items())


def split_scenes(split: str, n: int | None, root=None, seed: int = 0):
    """The first ``n`` scenes of ``split`` of the embedded world, generated first (with a progress bar) when the
    split holds fewer; ``n`` None: every scene the split holds (its standard size, generated, when it does not exist)."""
    from stamp_deploy.world.dataset import SPLIT_SIZES, first_scenes

    if n is None:
        with progress_bar(f"scenes of the {split} split", SPLIT_SIZES.get(split, 0)) as advance:
            return first_scenes(split, None, root=root, seed=seed, progress=advance)
    if n < 1:
        raise ValueError(f"--samples must be at least 1, got {n} (leave it out for every scene of the split)")
    with progress_bar(f"scenes of the {split} split", n) as advance:
        return first_scenes(split, n, root=root, seed=seed, progress=advance)
