"""`stamp bench accuracy` and `stamp bench efficiency`: the paper's comparison with its baselines, in one harness."""

from __future__ import annotations

import json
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
def accuracy(
    agents: List[str] = typer.Option(
        [],
        "--agent",
        help="A1, A2, ... in joining order (zoo names or package.module:factory; "
        "default: protocol, agent1 LiDAR voxels, agent2 camera, agent5 small camera).",
    ),
    protocol: str = typer.Option("protocol", "--protocol", help="STAMP's protocol (a zoo protocol entry)."),
    fits: Path = typer.Option(
        Path("exports/fits/protocol"),
        "--fits",
        help="STAMP pairs, FITS/<agent>/fit.json (fitted here when missing or stale).",
    ),
    baselines: Path = typer.Option(
        Path("exports/baselines"),
        "--baselines",
        help="Trained HEAL-style encoders and end-to-end models (trained here when missing or stale; resumable).",
    ),
    train_samples: int = typer.Option(100, help="Training scenes of every method (the first N of the train split)."),
    val_samples: int = typer.Option(50, help="Validation scenes of the STAMP fits."),
    epochs: int = typer.Option(
        10,
        help="Epochs per model (the zoo's 10 = the paper's 30 x 1/3): each HEAL-style encoder; "
        "the end-to-end model gets this times N.",
    ),
    fit_epochs: int = typer.Option(5, help="Epochs of each STAMP pair (the paper's 5)."),
    fit_hidden: int = typer.Option(64, help="Width of the pairs (the paper's 64; smaller for quick runs)."),
    fit_blocks: int = typer.Option(3, help="ConvNeXt blocks of the pairs (the paper's 3)."),
    samples: int = typer.Option(200, help="Test scenes (the first N of the test split)."),
    noise: List[float] = typer.Option([0.0, 0.2, 0.4], "--noise", help="Pose-noise sigma(s)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    json_out: Optional[Path] = typer.Option(
        None, "--json", help="Write the table, recipes and training costs as JSON."
    ),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="Write the table as markdown."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write AP@0.5 against the number of agent types as PNG."),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
) -> None:
    """The paper's Table 2: late fusion, end-to-end, HEAL-style and STAMP as agents join (A1, +A2, ...), AP@0.3 / AP@0.5
    per pose-noise level; trains whatever is missing first, every method on the same training scenes."""
    from stamp_deploy.baselines.roster import COMPARISON_AGENTS
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.evaluate.comparison import (
        ComparisonRecipe,
        comparison_checks,
        comparison_figure,
        comparison_markdown,
        evaluate_comparison,
        prepare_comparison,
    )

    if samples < 1 or not noise or any(s < 0 for s in noise):
        raise ValueError(f"--samples must be >= 1 and --noise non-negative, got {samples} and {noise}")
    recipe = ComparisonRecipe(
        train_samples, val_samples, epochs, FitRecipe(epochs=fit_epochs, hidden=fit_hidden, blocks=fit_blocks)
    )
    names = agents or list(COMPARISON_AGENTS)
    cmp = prepare_comparison(
        names,
        protocol,
        recipe,
        fits,
        baselines,
        root=root,
        seed=seed,
        stage=progress_bar,
        say=lambda m: console.print(m, highlight=False),
    )
    scenes = split_scenes("test", samples, root=root, seed=seed)
    with progress_bar("comparison on the test split", len(scenes)) as advance:
        result = evaluate_comparison(cmp, scenes, sigmas=noise, seed=seed, progress=advance)
    text = comparison_markdown(
        result, title=f"Heterogeneous detection on test ({len(scenes)} scenes), ego A1 = {names[0]}"
    )
    legend = "\n".join(f"A{i + 1} = {n}" for i, n in enumerate(names))
    console.print(text + "\n" + legend)
    checks = comparison_checks(result)
    for name, c in checks.items():
        console.print(
            f"{name}: {'holds' if c['holds'] else 'does NOT hold'} ({c['difference']:+.3f} AP@0.5 at {c['column']})",
            highlight=False,
        )
    t = cmp.training
    console.print(
        "training in this comparison: "
        + "; ".join(
            [f"STAMP pair {n}: {v['wall_s']:.0f} s" for n, v in t["STAMP"].items()]
            + [f"HEAL-style {n}: {v['wall_s']:.0f} s" for n, v in t["HEAL-style"].items()]
            + [f"end-to-end ({t['end-to-end']['epochs']} epochs): {t['end-to-end']['wall_s']:.0f} s"]
        ),
        highlight=False,
    )
    table = text + "\n" + "\n".join(f"- {line}" for line in legend.splitlines()) + "\n"
    if markdown:
        write_text(markdown, table)
        console.print(f"wrote {markdown}")
    write_results(results, "accuracy", table)
    if json_out:
        write_json(
            json_out,
            {
                "split": "test",
                "scenes": len(scenes),
                "agents": names,
                "protocol": protocol,
                "columns": {f"A{i + 1}": n for i, n in enumerate(names)},
                "recipe": recipe.to_dict(),
                "training": t,
                "results": result,
                "checks": checks,
            },
        )
        console.print(f"wrote {json_out}")
    if plot:
        from stamp_deploy.world.preview import save_figure

        save_figure(comparison_figure(result), plot)
        console.print(f"wrote {plot}")


@clean_errors
def efficiency(
    agents: int = typer.Option(
        8,
        "--agents",
        help="Heterogeneous agents A1..AN of the roster (the four of the accuracy table, "
        "then size variants; at most 8).",
    ),
    width: int = typer.Option(
        4,
        "--width",
        help="Channel-width multiplier of every roster encoder. 4 (the default): about 15x the "
        "zoo's encoder FLOPs, 0.3 to 22 M parameters, the paper's order of encoder size; 1: the zoo's own "
        "encoders, sized to train on two CPU cores. The pairs keep the paper's size either way.",
    ),
    scenes: int = typer.Option(8, help="Training scenes every method's training runs on (the same for all)."),
    model_epochs: int = typer.Option(
        30, help="Epochs of a model (protocol, HEAL base, HEAL encoder); end-to-end gets this times n."
    ),
    pair_epochs: int = typer.Option(5, help="Epochs of a STAMP pair."),
    epochs_run: int = typer.Option(
        1, help="Epochs really run per component (its recipe's time = seconds per epoch x recipe epochs)."
    ),
    fit_hidden: int = typer.Option(64, help="Width of the pairs (the paper's 64)."),
    fit_blocks: int = typer.Option(3, help="ConvNeXt blocks of the pairs (the paper's 3)."),
    work: Optional[Path] = typer.Option(
        None, "--work", help="Scratch folder (default: a temporary one, removed afterwards)."
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write every measurement and the accounting as JSON."),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Write trained parameters and cumulative training time as PNG."
    ),
) -> None:
    """The paper's training-cost figure: trained parameters and measured training wall time of STAMP (protocol included),
    HEAL-style and end-to-end as 1..N heterogeneous agents join, every method's own training code on the same scenes,
    each component in a fresh process; by default with the roster's encoders at the paper's order of size (--width 4)."""
    import shutil
    import tempfile

    from stamp_deploy.baselines.roster import roster_architectures
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.evaluate.efficiency import CostRecipe, efficiency_figure, measure_training_costs
    from stamp_deploy.world.dataset import default_dataset

    if agents < 2:
        raise ValueError(f"--agents must be at least 2, got {agents}")
    if width < 1:
        raise ValueError(f"--width must be a positive integer, got {width}")
    archs = roster_architectures(agents, width=width)
    cost = CostRecipe(
        model_epochs, pair_epochs, scenes, epochs_run, fit=FitRecipe(hidden=fit_hidden, blocks=fit_blocks)
    )
    train, val = split_scenes("train", scenes, root=root, seed=seed), split_scenes("val", 1, root=root, seed=seed)
    data = default_dataset(root, seed)
    scratch = Path(work) if work else Path(tempfile.mkdtemp(prefix="stamp-efficiency-"))
    try:
        world = json.loads((Path(data) / "world.json").read_text())
        r = measure_training_costs(
            archs,
            train,
            val,
            cost,
            scratch,
            data_id={"world_digest": world["digest"], "dataset_seed": seed},
            progress=lambda m: console.print(m, highlight=False),
        )
        r["encoder_width"] = width
    finally:
        if work is None:
            shutil.rmtree(scratch, ignore_errors=True)
    pa = r["per_additional_agent"]
    console.print(f"roster encoders at {width}x the zoo's channel width", highlight=False)
    console.print(
        f"one-time: protocol (= HEAL's base) {r['one_time']['protocol_or_base_s']:.0f} s "
        f"({model_epochs} epochs x {r['one_time']['protocol_or_base_s_per_epoch']:.1f} s), protocol feature cache "
        f"{r['one_time']['protocol_feature_cache_s']:.1f} s",
        highlight=False,
    )
    for p in pa["agents"]:
        console.print(
            f"A{p['index']} {p['agent']} ({r['per_agent'][p['agent']]['heal']['parameters'] / 1e6:.2f} M parameters "
            f"HEAL-style trains): HEAL-style {p['heal_s']:.0f} s, STAMP {p['stamp_s']:.0f} s "
            f"({p['heal_over_stamp']:.2f}x)",
            highlight=False,
        )
    console.print(
        f"per additional agent: HEAL-style {pa['heal_mean_s']:.0f} s, STAMP {pa['stamp_mean_s']:.0f} s, "
        f"ratio {pa['heal_over_stamp_mean']:.2f}x (STAMP at most 1/7 of HEAL: {'yes' if pa['stamp_at_most_a_seventh_of_heal'] else 'no'})",
        highlight=False,
    )
    for m, c in r["curves"].items():
        console.print(
            f"{m}: cumulative s "
            + ", ".join(f"{s:.0f}" for s in c["seconds"])
            + "; parameters "
            + ", ".join(f"{p / 1e6:.2f}M" for p in c["parameters"]),
            highlight=False,
        )
    if json_out:
        write_json(json_out, r)
        console.print(f"wrote {json_out}")
    if plot:
        from stamp_deploy.world.preview import save_figure

        save_figure(efficiency_figure(r), plot)
        console.print(f"wrote {plot}")


def register(app: typer.Typer) -> None:
    """Add ``accuracy`` and ``efficiency`` to the ``stamp bench`` app."""
    app.command("accuracy")(accuracy)
    app.command("efficiency")(efficiency)
