"""`stamp zoo ...`: list, show and (re)train the published models."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from .errors import clean_errors

app = typer.Typer(help="The model zoo: published protocol and reference agent models.", no_args_is_help=True)
console = Console()


def _fmt(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


@app.command("list")
@clean_errors
def list_(
    as_json: bool = typer.Option(
        False, "--json", help="Print a JSON list (name, kind, modality, task, feature_spec, ...)."
    ),
    zoo: Optional[Path] = typer.Option(None, help="Zoo folder (default: $STAMP_ZOO or the shipped zoo)."),
) -> None:
    """List the zoo's models."""
    from stamp_deploy.zoo.registry import list_cards

    cards = list_cards(zoo)
    if as_json:
        typer.echo(json.dumps([c.summary() for c in cards], indent=2))
        return
    table = Table(title="stamp zoo")
    for col in ("name", "kind", "modality", "task", "feature C×H×W", "params", "non-collab", "collab σ=0"):
        table.add_column(col)
    for c in cards:
        m = c.metrics
        key = m.get("main_metric", "")
        s = c.feature_spec
        table.add_row(
            c.name,
            c.kind,
            c.modality,
            c.task,
            f"{s.channels}×{s.height}×{s.width}",
            f"{c.num_params:,}",
            f"{key} {_fmt(m['noncollab']['sigma=0.0'].get(key))}",
            _fmt(m["collab"]["sigma=0.0"].get(key)),
        )
    console.print(table)


@app.command()
@clean_errors
def show(
    name: str = typer.Argument(..., help="Zoo entry."),
    as_json: bool = typer.Option(False, "--json", help="Print the whole card as JSON."),
    zoo: Optional[Path] = typer.Option(None, help="Zoo folder."),
) -> None:
    """Show one model card (architecture, FeatureSpec, recipe, metrics, digest)."""
    from stamp_deploy.zoo.registry import load_card, sha256_file

    card = load_card(name, zoo)
    if as_json:
        typer.echo(json.dumps(card.to_dict(), indent=2))
        return
    ok = sha256_file(card.weights_path) == card.sha256 if card.weights_path.exists() else False
    console.print(f"[bold]{card.name}[/] ({card.kind}, {card.modality}, {card.task}) — {card.description}")
    if card.protocol:
        console.print(f"protocol: {card.protocol['id']} v{card.protocol['version']}")
    console.print(f"feature spec: {card.feature_spec.to_dict()}")
    console.print(
        f"weights: {card.weights} ({card.file_size / 1e6:.2f} MB, {card.num_params:,} parameters), sha256 "
        f"{card.sha256[:16]}… {'[green]matches[/]' if ok else '[red]DOES NOT MATCH[/]'}"
    )
    console.print(
        f"trained: {card.training['epochs']} epochs in {card.training['wall_s'] / 60:.1f} min on "
        f"{card.recipe['data']['train_samples']} scenes; reproduce with `{card.reproduce}`"
    )
    table = Table(title=f"test split ({card.recipe['data']['test_samples']} scenes)")
    keys = [k for k in card.metrics["noncollab"]["sigma=0.0"] if not k.startswith("num_")]
    table.add_column("setting")
    for k in keys:
        table.add_column(k, justify="right")
    table.add_row("non-collaborative", *[_fmt(card.metrics["noncollab"]["sigma=0.0"][k]) for k in keys])
    for sig, row in card.metrics["collab"].items():
        table.add_row(f"collaborative {sig}", *[_fmt(row[k]) for k in keys])
    console.print(table)


@app.command()
@clean_errors
def train(
    name: Optional[str] = typer.Argument(None, help="Zoo entry to train (see `stamp zoo list`)."),
    all_: bool = typer.Option(False, "--all", help="Train every zoo entry."),
    zoo: Optional[Path] = typer.Option(None, help="Where to publish weights and cards (default: the zoo)."),
    root: Optional[Path] = typer.Option(
        None, "--root", help="Dataset root (default $STAMP_DATA or ~/.cache/stamp/world)."
    ),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
    train_samples: int = typer.Option(600, help="Training scenes (the split is generated if missing)."),
    test_samples: int = typer.Option(200, help="Test scenes for the card's metrics."),
    epochs: Optional[int] = typer.Option(None, help="Override the zoo recipe's epochs (the card records it)."),
    work: Optional[Path] = typer.Option(None, help="Checkpoint folder (default ~/.cache/stamp/train); reruns resume."),
) -> None:
    """Train zoo models with homogeneous collaboration and publish their cards (resumable)."""
    from dataclasses import replace

    from stamp_deploy.world.dataset import default_dataset, generate_split
    from stamp_deploy.world.simulate import WorldConfig
    from stamp_deploy.zoo.definitions import DEFINITIONS
    from stamp_deploy.zoo.registry import zoo_dir
    from stamp_deploy.zoo.trainer import NOISE_LEVELS, ZOO_RECIPE, train_entry

    from .progress import format_losses, progress_bar

    if all_ == (name is not None):
        raise ValueError("give a zoo entry NAME or --all (not both)")
    names = list(DEFINITIONS) if all_ else [name]
    for n in names:
        if n not in DEFINITIONS:
            raise ValueError(f"no zoo definition named {n!r} (known: {', '.join(DEFINITIONS)})")
    recipe = (
        ZOO_RECIPE
        if epochs is None
        else replace(ZOO_RECIPE, epochs=epochs, lr_step=max(1, min(ZOO_RECIPE.lr_step, epochs - 1)))
    )
    data = default_dataset(root, seed)
    with progress_bar("simulating scenes", train_samples + test_samples) as advance:
        generate_split(data, "train", train_samples, WorldConfig(), seed=seed, workers=2, progress=advance)
        generate_split(data, "test", test_samples, WorldConfig(), seed=seed, workers=2, progress=advance)
    extra = [
        f"--{k} {v}"
        for k, v, default in (
            ("train-samples", train_samples, 600),
            ("test-samples", test_samples, 200),
            ("seed", seed, 0),
            ("epochs", epochs, None),
        )
        if v != default
    ]
    out = zoo or zoo_dir()
    work = work or Path.home() / ".cache" / "stamp" / "train"
    t_all = time.perf_counter()
    for n in names:
        steps = recipe.epochs * ((train_samples + recipe.batch_size - 1) // recipe.batch_size)
        with progress_bar(f"train {n}", steps) as advance:
            card = train_entry(
                n,
                data,
                out,
                work,
                recipe,
                train_samples,
                test_samples,
                on_step=lambda k, parts: advance(k, format_losses(parts)),
                reproduce=" ".join(["stamp zoo train", n, *extra]),
            )
        m = card.metrics
        key = m["main_metric"]
        console.print(
            f"[bold]{n}[/]: {key} non-collab {_fmt(m['noncollab']['sigma=0.0'][key])}, collab "
            + ", ".join(f"σ={s} {_fmt(m['collab'][f'sigma={s}'][key])}" for s in NOISE_LEVELS)
            + f"  ({card.training['wall_s'] / 60:.1f} min) -> {card.path}"
        )
    console.print(f"done in {(time.perf_counter() - t_all) / 60:.1f} min")
