"""`stamp bench adversarial`: the paper's adversarial-robustness table on the baselines of `stamp bench accuracy`."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from stamp_deploy.atomic import write_json, write_text

from .errors import clean_errors
from .progress import progress_bar, split_scenes
from .report import RESULTS_HELP, write_results

console = Console()


@clean_errors
def adversarial(
    agents: List[str] = typer.Option(
        [],
        "--agent",
        help="The agents of `stamp bench accuracy` (its default: protocol, agent1 LiDAR "
        "voxels, agent2 camera, agent5 small camera); its trained baselines are reused.",
    ),
    victim: Optional[str] = typer.Option(
        None,
        "--victim",
        help="The ego under attack (default A2: not the protocol model, whose "
        "STAMP attacker would hold its whole model).",
    ),
    attacker: Optional[str] = typer.Option(None, "--attacker", help="The malicious neighbour, CAV 1 (default A1)."),
    protocol: str = typer.Option("protocol", "--protocol", help="STAMP's protocol (a zoo protocol entry)."),
    fits: Path = typer.Option(
        Path("exports/fits/protocol"),
        "--fits",
        help="STAMP pairs, FITS/<agent>/fit.json (fitted here when missing or stale).",
    ),
    baselines: Path = typer.Option(
        Path("exports/baselines"),
        "--baselines",
        help="Trained HEAL-style encoders, end-to-end models and the "
        "HEAL-style victim's own fusion and decoder (trained here when missing or stale; resumable).",
    ),
    train_samples: int = typer.Option(100, help="Training scenes of every method (as `stamp bench accuracy`)."),
    val_samples: int = typer.Option(50, help="Validation scenes of the STAMP fits."),
    epochs: int = typer.Option(10, help="Epochs per model (as `stamp bench accuracy`)."),
    fit_epochs: int = typer.Option(5, help="Epochs of each STAMP pair."),
    fit_hidden: int = typer.Option(64, help="Width of the pairs."),
    fit_blocks: int = typer.Option(3, help="ConvNeXt blocks of the pairs."),
    samples: int = typer.Option(
        100, help="Test scenes (the first N of the test split; those whose CAV 1 is out of range are skipped)."
    ),
    epsilons: List[float] = typer.Option(
        [0.1, 0.3, 1.0],
        "--epsilon",
        help="L-infinity bound of the perturbation, in units of the "
        "message's per-channel std (repeat for several: each is a row of the table).",
    ),
    steps: int = typer.Option(15, "--steps", help="PGD steps."),
    step_size: Optional[float] = typer.Option(
        None, "--step-size", help="PGD step, in units of the per-channel std (default 2.5 x epsilon / steps)."
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the attack's random start)."),
    json_out: Optional[Path] = typer.Option(
        None, "--json", help="Write the table, the setting and the losses as JSON."
    ),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="Write the table as markdown."),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Write AP@0.5 before and after, ours beside the paper's, as PNG."
    ),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """The paper's adversarial-robustness table: a neighbour (CAV 1) perturbs the feature it sends (PGD, L-infinity bound) to
    break the ego's detections; the victim's AP@0.5 before and after, for end-to-end (white box: shared fusion and decoder),
    HEAL-style (shared encoder space, the victim's own fusion and decoder) and STAMP (the protocol model only)."""
    from stamp_deploy.baselines.roster import COMPARISON_AGENTS
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.evaluate.adversarial import (
        AttackRecipe,
        adversarial_bench,
        adversarial_figure,
        adversarial_markdown,
        attack_roles,
        train_heal_victim,
    )
    from stamp_deploy.evaluate.comparison import ComparisonRecipe, prepare_comparison

    if samples < 1 or not epsilons:
        raise ValueError(f"--samples must be >= 1 and --epsilon given at least once, got {samples} and {epsilons}")
    attacks = [AttackRecipe(epsilon=e, steps=steps, step_size=step_size, seed=seed) for e in dict.fromkeys(epsilons)]
    recipe = ComparisonRecipe(
        train_samples, val_samples, epochs, FitRecipe(epochs=fit_epochs, hidden=fit_hidden, blocks=fit_blocks)
    )
    names = agents or list(COMPARISON_AGENTS)
    for role, name in (("--victim", victim), ("--attacker", attacker)):
        if name is not None and name not in names:
            raise ValueError(f"{role} {name!r} is not one of the agents ({', '.join(names)})")
    if (victim or names[1]) == protocol:
        raise ValueError(
            f"the victim {protocol!r} is the protocol model itself: a STAMP attacker holds it, so it would attack STAMP white "
            "box; choose another --victim"
        )
    say = lambda m: console.print(m, highlight=False)  # noqa: E731
    cmp = prepare_comparison(
        names, protocol, recipe, fits, baselines, root=root, seed=seed, stage=progress_bar, say=say
    )
    victim, attacker = attack_roles(cmp, victim, attacker)
    own, cost = train_heal_victim(cmp, victim, baselines, root=root, seed=seed, stage=progress_bar, say=say)
    scenes = split_scenes("test", samples, root=root, seed=seed)
    with progress_bar(f"attack {attacker} -> {victim} on the test split", len(scenes)) as advance:
        r = adversarial_bench(cmp, scenes, own, attacks, victim, attacker, progress=advance)
    r["training"] = {"HEAL-style victim's own fusion and decoder": cost}
    table = adversarial_markdown(r)
    console.print(table, highlight=False)
    for label, c in r["checks"]["stamp_drop_smaller_than_end_to_end"].items():
        console.print(
            f"{label}: STAMP's AP@0.5 drop smaller than end-to-end's: {'holds' if c['holds'] else 'does NOT hold'} "
            f"({c['stamp_drop']:.3f} vs {c['end_to_end_drop']:.3f})",
            highlight=False,
        )
    if markdown:
        write_text(markdown, table + "\n")
        console.print(f"wrote {markdown}")
    write_results(results, "adversarial", adversarial_markdown(r, notes=False))
    if json_out:
        write_json(json_out, {**r, "recipe": recipe.to_dict()})
        console.print(f"wrote {json_out}")
    if plot:
        from stamp_deploy.world.preview import save_figure

        save_figure(adversarial_figure(r), plot)
        console.print(f"wrote {plot}")


def register(app: typer.Typer) -> None:
    """Add ``adversarial`` to the ``stamp bench`` app."""
    app.command("adversarial")(adversarial)
