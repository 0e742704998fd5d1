"""`stamp fit-adapter`: fit an agent's adapter/reverter pair against a protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors
from .progress import progress_bar

console = Console()


@clean_errors
def fit_adapter(
    agent: str = typer.Argument(..., help="Zoo agent name, or package.module:factory for your own model."),
    protocol: str = typer.Option("protocol", "--protocol", help="Zoo protocol to align with."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for pair.safetensors and fit.json (resumes if interrupted); "
                                       "default exports/fits/PROTOCOL[-LOSS][-KIND]/AGENT."),
    loss: str = typer.Option("both", "--loss", help="Loss terms: feature, decision or both (the ablation)."),
    epochs: int = typer.Option(5, help="Epochs (lr 0.01, x0.1 after the first)."),
    lr: float = typer.Option(0.01, help="Initial learning rate."),
    hidden: int = typer.Option(64, help="Hidden width of adapter and reverter."),
    blocks: int = typer.Option(3, help="Feature-pattern blocks."),
    kind: str = typer.Option("convnext", help="Feature-pattern module: convnext, conv1x1 or attention."),
    revert_context: str = typer.Option("protocol", help="Reverter's decision loss: protocol (every CAV reverted, the paper) "
                                       "or ego (the ego keeps its own feature, as deployed)."),
    train_samples: int = typer.Option(100, help="Paired training scenes."),
    val_samples: int = typer.Option(50, help="Validation scenes for fit.json's measures."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fit (and of the dataset)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Feature cache root (default ~/.cache/stamp/features)."),
) -> None:
    """Fit an adapter (local -> protocol) and reverter (protocol -> local) with everything else frozen."""
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.cfa.job import default_fit_dir
    from stamp_deploy.cfa.job import fit_adapter as run_fit

    out = out or default_fit_dir(agent, protocol, loss, kind)
    recipe = FitRecipe(epochs=epochs, lr=lr, seed=seed, loss=loss, hidden=hidden, blocks=blocks, kind=kind,
                       revert_context=revert_context)
    fit = run_fit(agent, protocol, out, recipe, train_samples, val_samples, root=root, seed=seed, cache_root=cache,
                  stage=progress_bar)
    v = fit["validation"]
    w = fit["wall_s"]
    console.print(
        f"pair: {fit['num_parameters']['total']:,} parameters; fit {w['fit']:.0f} s; feature caches "
        f"{sum(w['feature_cache_build'].values()):.0f} s (reused: "
        f"{', '.join(k for k, c in fit['feature_cache'].items() if c['reused']) or 'none'}), instead of "
        f"{w['encoders_without_cache']:.0f} s of frozen-encoder passes without them"
    )
    console.print(
        f"validation on {v['scenes']} scenes: feature MSE adapt {v['feature_mse_adapt']:.4f}, revert {v['feature_mse_revert']:.4f}; "
        f"protocol {v['protocol_metric_on_adapted']} on adapted, local {v['local_metric_on_reverted']} on reverted"
    )
    console.print(f"wrote {out / 'pair.safetensors'} and {out / 'fit.json'}")
