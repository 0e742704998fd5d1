"""`stamp fit-adapter`: fit an agent's adapter/reverter pair against a protocol (or a plan of many pairs),
in one process or data-parallel under torchrun."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.text import Text

from .errors import clean_errors
from .progress import progress_bar

console = Console()


@clean_errors
def fit_adapter(
    agent: Optional[str] = typer.Argument(
        None, help="Zoo agent name, or package.module:factory for your own model (leave out with --plan)."
    ),
    protocol: str = typer.Option("protocol", "--protocol", help="Zoo protocol to align with."),
    out: Optional[Path] = typer.Option(
        None,
        "--out",
        help="Folder for pair.safetensors and fit.json (resumes if interrupted); "
        "default exports/fits/PROTOCOL[-LOSS][-KIND]/AGENT.",
    ),
    plan: Optional[Path] = typer.Option(
        None,
        "--plan",
        help="Fit every pair of a plan file (JSON or TOML; format in "
        "stamp_deploy.cfa.plan) or of a plan shipped in the zoo, by name (table3: the "
        "heterogeneous table's pairs as deployed), skipping pairs already fitted and valid. The other "
        "options are the defaults of its pairs.",
    ),
    opv2v: Optional[Path] = typer.Option(
        None,
        "--opv2v",
        help="Fit on an OPV2V-layout folder (its train/ and validate/ or val/ splits) instead of the simulated world.",
    ),
    loss: str = typer.Option("both", "--loss", help="Loss terms: feature, decision or both (the ablation)."),
    epochs: int = typer.Option(5, help="Epochs (lr 0.01, x0.1 after the first)."),
    lr: float = typer.Option(0.01, help="Initial learning rate."),
    batch_size: int = typer.Option(
        2, "--batch-size", help="Scenes per step: the global batch, split over the processes under torchrun."
    ),
    hidden: int = typer.Option(64, help="Hidden width of adapter and reverter."),
    blocks: int = typer.Option(3, help="Feature-pattern blocks."),
    kind: str = typer.Option("convnext", help="Feature-pattern module: convnext, conv1x1 or attention."),
    revert_context: str = typer.Option(
        "protocol",
        help="Reverter's decision loss: protocol (every CAV reverted, the paper) "
        "or ego (the ego keeps its own feature, as deployed).",
    ),
    weight: Optional[list[str]] = typer.Option(
        None,
        "--weight",
        help="NAME=VALUE: the weight of one loss term (repeatable; "
        "feature_adapt, feature_revert, feature_cycle, decision_adapt, "
        "decision_revert; the paper's 0.5 each).",
    ),
    train_samples: int = typer.Option(100, help="Paired training scenes."),
    val_samples: int = typer.Option(50, help="Validation scenes for fit.json's measures."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fit (and of the dataset)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Feature cache root (default ~/.cache/stamp/features)."),
    feature_cache: bool = typer.Option(
        True,
        "--feature-cache/--no-feature-cache",
        help="Cache the frozen encoders' outputs (default), or run the encoders at every step.",
    ),
    backend: str = typer.Option(
        "auto",
        "--backend",
        help="torch.distributed backend under torchrun: auto (nccl with GPUs, else gloo), gloo or nccl.",
    ),
) -> None:
    """Fit an adapter (local -> protocol) and reverter (protocol -> local) with everything else frozen.

    Under torchrun (`torchrun --nproc-per-node N $(which stamp) fit-adapter ...`) the fit is
    data-parallel (DistributedDataParallel); rank 0 writes the results.
    """
    if (agent is None) == (plan is None):
        raise ValueError("give an AGENT to fit, or --plan PLAN to fit many pairs (not both)")
    if plan is not None and out is not None:
        raise ValueError('--out names the folder of one fit; in a plan each pair has its own "out"')
    if train_samples < 1 or val_samples < 1:
        raise ValueError(f"--train-samples and --val-samples must be positive, got {train_samples} and {val_samples}")
    from stamp_deploy.cfa.distributed import init_from_env, shutdown
    from stamp_deploy.cfa.fit import FitRecipe, parse_weights
    from stamp_deploy.cfa.job import default_fit_dir
    from stamp_deploy.cfa.job import fit_adapter as run_fit

    recipe = FitRecipe(
        epochs=epochs,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        loss=loss,
        hidden=hidden,
        blocks=blocks,
        kind=kind,
        revert_context=revert_context,
        weights=parse_weights(weight or []),
    )
    ranks = init_from_env(backend)
    finished = False
    try:
        say = console.print if ranks.is_main else (lambda *a, **k: None)
        stage = progress_bar if ranks.is_main else None
        notice = lambda text: say(Text(text, style="dim"))  # noqa: E731  (plain text: paths are not markup)
        if ranks.distributed:
            say(f"data-parallel fit: {ranks.world_size} processes, {ranks.backend}, global batch {batch_size}")
        if plan is not None:
            _fit_plan(
                plan,
                recipe,
                protocol,
                train_samples,
                val_samples,
                opv2v,
                seed,
                root,
                cache,
                feature_cache,
                ranks,
                stage,
                notice,
                say,
            )
        else:
            out = out or default_fit_dir(agent, protocol, recipe)
            fit = run_fit(
                agent,
                protocol,
                out,
                recipe,
                train_samples,
                val_samples,
                root=root,
                seed=seed,
                cache_root=cache,
                stage=stage,
                opv2v=opv2v,
                feature_cache=feature_cache,
                ranks=ranks,
                notice=notice,
            )
            _summary(fit, say)
            say(f"wrote {out / 'pair.safetensors'} and {out / 'fit.json'}", highlight=False)
        finished = True
    finally:
        shutdown(ranks, barrier=finished)  # a failed rank does not wait for ranks that may never come


def _summary(fit: dict, say) -> None:
    v = fit["validation"]
    w = fit["wall_s"]
    if any(c["dir"] is None for c in fit["feature_cache"].values()):
        cached = "no feature cache: the frozen encoders ran at every step"
    else:
        cached = (
            f"feature caches {sum(w['feature_cache_build'].values()):.0f} s (reused: "
            f"{', '.join(k for k, c in fit['feature_cache'].items() if c['reused']) or 'none'}), instead of "
            f"{w['encoders_without_cache']:.0f} s of frozen-encoder passes without them"
        )
    say(f"pair: {fit['num_parameters']['total']:,} parameters; fit {w['fit']:.0f} s; {cached}", highlight=False)
    say(
        f"validation on {v['scenes']} scenes: feature MSE adapt {v['feature_mse_adapt']:.4f}, revert {v['feature_mse_revert']:.4f}; "
        f"protocol {v['protocol_metric_on_adapted']} on adapted, local {v['local_metric_on_reverted']} on reverted",
        highlight=False,
    )


def _fit_plan(
    plan,
    recipe,
    protocol,
    train_samples,
    val_samples,
    opv2v,
    seed,
    root,
    cache,
    feature_cache,
    ranks,
    stage,
    notice,
    say,
) -> None:
    from stamp_deploy.cfa.plan import RECIPE_KEYS, fit_plan, load_plan

    defaults = {
        "protocol": protocol,
        "loss": recipe.loss,
        "train_samples": train_samples,
        "val_samples": val_samples,
        "opv2v": None if opv2v is None else str(opv2v),
        "recipe": {k: v for k, v in recipe.to_dict().items() if k in RECIPE_KEYS},
    }
    pairs = load_plan(plan, defaults)
    n = len(pairs)
    say(f"plan {plan}: {n} pairs", highlight=False)

    def report(k, pair, event, detail) -> None:
        head = f"[{k + 1}/{n}] {pair.label}"
        if event == "skip":
            say(Text(f"{head}: skipped, already fitted and valid ({pair.out})"))
        elif event == "fit":
            say(Text(f"{head}: fitting ({detail}) -> {pair.out}"))
        else:
            _summary(detail, say)
            say(Text(f"{head}: fitted ({detail['wall_s']['fit']:.0f} s) -> {pair.out}"))

    summary = fit_plan(
        pairs,
        root=root,
        seed=seed,
        cache_root=cache,
        feature_cache=feature_cache,
        ranks=ranks,
        stage=stage,
        notice=notice,
        report=report,
    )
    fitted = sum(s["status"] == "fitted" for s in summary)
    say(f"plan done: {n} pairs, {fitted} fitted now, {n - fitted} already fitted and skipped")
