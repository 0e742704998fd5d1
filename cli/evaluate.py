"""`stamp eval ...`: run models over a split and report their metrics."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

from stamp_deploy.atomic import write_json, write_text

from .errors import clean_errors
from .progress import progress_bar, split_scenes
from .report import RESULTS_HELP, write_results

app = typer.Typer(
    help="Evaluate models on the simulated world (non-collaborative and collaborative, with pose noise).",
    no_args_is_help=True,
)
console = Console()


@app.command()
@clean_errors
def agent(
    ref: str = typer.Argument(..., help="Zoo entry, or package.module:factory for your own model."),
    split: str = typer.Option("test", help="Split to evaluate on."),
    samples: Optional[int] = typer.Option(None, help="Evaluate on the first N scenes only."),
    noise: List[float] = typer.Option(
        [0.0, 0.2, 0.4], "--noise", help="Pose-noise sigma(s): metres on x, y and degrees on yaw."
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    neighbour: Optional[str] = typer.Option(
        None, help="Also let the other CAVs run this model and fuse its raw, resized features (no alignment)."
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the metrics as JSON."),
) -> None:
    """One agent model as ego of every scene: non-collaborative, with homogeneous collaboration,
    and optionally with a different neighbour model whose features are not aligned."""
    from stamp_deploy.models.runner import evaluate_model
    from stamp_deploy.zoo.resolve import resolve_agent

    model = resolve_agent(ref)
    other = resolve_agent(neighbour) if neighbour else None
    scenes = split_scenes(split, samples, root=root, seed=seed)
    rows = {}
    with progress_bar(f"evaluating {ref}", len(scenes) * (1 + len(noise) * (2 if other else 1))) as advance:
        rows["non-collaborative"] = evaluate_model(model, scenes, collaborate=False, progress=advance)
        for sigma in noise:
            rows[f"collaborative sigma={sigma}"] = evaluate_model(
                model, scenes, collaborate=True, sigma=sigma, seed=seed, progress=advance
            )
        for sigma in noise if other else ():
            rows[f"with {neighbour} unaligned sigma={sigma}"] = evaluate_model(
                model, scenes, collaborate=True, sigma=sigma, seed=seed, progress=advance, neighbour_model=other
            )
    keys = [k for k in rows["non-collaborative"] if not k.startswith("num_")]
    table = Table(title=f"{ref} on {split} ({len(scenes)} scenes); main metric {model.main_metric}")
    table.add_column("setting")
    for k in keys:
        table.add_column(k, justify="right")
    for name, r in rows.items():
        table.add_row(name, *[f"{r[k]:.3f}" for k in keys])
    console.print(table)
    if json_out:
        write_json(
            json_out,
            {
                "model": ref,
                "neighbour": neighbour,
                "split": split,
                "scenes": len(scenes),
                "main_metric": model.main_metric,
                "results": rows,
            },
        )


@app.command()
@clean_errors
def hetero(
    fits: Optional[Path] = typer.Option(
        None,
        "--fits",
        help="Folder with one `stamp fit-adapter` output per agent, FITS/<agent>/fit.json "
        "(default exports/fits/protocol).",
    ),
    groups: Optional[Path] = typer.Option(
        None, "--groups", help="Groups file: who collaborates with whom, through which pairs."
    ),
    agents: List[str] = typer.Option(
        [],
        "--agent",
        help="Agents of the setting (they run on the CAVs): zoo names or "
        "package.module:factory (default: the zoo's four agents).",
    ),
    egos: List[str] = typer.Option([], "--ego", help="Agents scored as ego, among --agent (default: all of them)."),
    setting: List[str] = typer.Option(
        [], "--setting", help="Rows to compute: non-collab, 'collab w/o CFA', STAMP (default: all)."
    ),
    variant: List[str] = typer.Option(
        [],
        "--variant",
        help="LABEL=FITS: an extra row 'STAMP (LABEL)' with the pairs in FITS "
        "(e.g. a loss ablation), evaluated in the same pass.",
    ),
    split: str = typer.Option("test", help="Split to evaluate on."),
    samples: Optional[int] = typer.Option(None, help="Evaluate on the first N scenes only."),
    noise: List[float] = typer.Option([0.0, 0.2, 0.4], "--noise", help="Pose-noise sigma(s)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="Write the table as markdown."),
    figure: Optional[Path] = typer.Option(
        None, "--figure", help="PNG of fused features and outputs before/after alignment for one scene."
    ),
    runtime: Optional[Path] = typer.Option(
        None,
        "--runtime",
        help="Also run STAMP through onnxruntime: packs in this folder "
        "(GROUP--AGENT, exported from the pairs when missing or stale), one engine per agent, "
        "real wire messages; adds the row 'STAMP (onnxruntime)'.",
    ),
    agent_packs: Path = typer.Option(
        Path("exports/agents"),
        "--agent-packs",
        help="With --runtime: the zoo agents' fusion + "
        "decoder packs (exported here when missing or stale), so their fusion and decoders run "
        "in onnxruntime too.",
    ),
    wire: str = typer.Option(
        "fp32",
        "--wire",
        help="Codec of the wire messages with --runtime: fp32, fp16, int8, sparse-fp16, "
        "sparse-int8, sparse-fp32 or auto (float32/float16 are fp32/fp16).",
    ),
    budget_kb: Optional[float] = typer.Option(
        None,
        "--budget-kb",
        help="With --runtime: bytes per message at most (KB of 1000 bytes); "
        "each sender's engine sends the densest encoding of --wire that fits.",
    ),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
    latency: List[int] = typer.Option(
        [],
        "--latency",
        help="Latency in ms (repeatable, e.g. 0 100 200 300 400): evaluate on the split's 10 Hz sequences instead, "
        "every message as late as that, at clean poses, with and without motion compensation "
        "(row 'STAMP (motion compensated)').",
    ),
    correct: bool = typer.Option(
        False,
        "--correct",
        help="Add the row 'STAMP (pose corrected)': each message's pose registered on the ego's view.",
    ),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="PNG of each ego's main metric against the noise level (or the latency), one line per row."
    ),
) -> None:
    """The paper's heterogeneous table: non-collab vs. collab w/o CFA vs. STAMP, per agent and noise level (or
    latency)."""
    from stamp_deploy.evaluate.report import hetero_markdown
    from stamp_deploy.evaluate.setting import hetero_setting, run_hetero

    say = lambda m: console.print(m, highlight=False)  # noqa: E731
    run = hetero_setting(
        fits=fits,
        groups=groups,
        agents=agents,
        egos=egos,
        settings=setting,
        variants=variant,
        runtime=runtime,
        agent_packs=agent_packs,
        wire=wire,
        budget_kb=budget_kb,
        root=root,
        seed=seed,
        say=say,
        compensate=bool(latency),
        correct=correct,
    )
    if latency:
        from stamp_deploy.world.dataset import SEQUENCE_SPLIT_SIZES, first_sequences

        with progress_bar(f"generating the {split} sequences", samples or SEQUENCE_SPLIT_SIZES[split]) as advance:
            scenes = first_sequences(split, samples, root=root, seed=seed, progress=advance)
        kind = "sequences"
    else:
        scenes, kind = split_scenes(split, samples, root=root, seed=seed), "scenes"
    with progress_bar("heterogeneous evaluation", len(scenes)) as advance:
        result = run_hetero(run, scenes=scenes, sigmas=noise, seed=seed, progress=advance, latencies=latency)
    metrics = run.main_metrics
    text = hetero_markdown(result, metrics, title=f"Heterogeneous collaboration on {split} ({len(scenes)} {kind})")
    console.print(text)
    if runtime is not None:
        _runtime_summary(run, result, budget_kb)
    corrections = None
    if run.correction_log:
        from stamp_deploy.evaluate.setting import correction_summary

        corrections = correction_summary(run.correction_log)
        for sigma, c in corrections.items():
            console.print(
                f"pose correction at {sigma}: {c['corrected']} of {c['messages']} messages corrected "
                f"({c['beyond_bound']} beyond the bound); registration error {c['before_m']:.3f} -> {c['after_m']:.3f} m, "
                f"heading {c['before_deg']:.3f} -> {c['after_deg']:.3f} deg",
                highlight=False,
            )
    if plot:
        from stamp_deploy.evaluate.figures import axis_figure
        from stamp_deploy.world.preview import save_figure

        console.print(f"wrote {save_figure(axis_figure(result, metrics), plot)}")
    if markdown:
        write_text(markdown, text + "\n")
    write_results(results, "hetero-latency" if latency else "hetero-correction" if correct else "hetero", text)
    if json_out:
        write_json(
            json_out,
            {
                "split": split,
                kind: len(scenes),
                "latencies_ms": list(latency) or None,
                "pose_correction": corrections,
                "freshness": "none: the evaluation replays its messages (its engines check no freshness)",
                "settings": run.rows,
                "main_metrics": metrics,
                "results": result,
                "fits": str(run.fits) if run.fits else None,
                "groups": str(groups) if groups else None,
                "variants": dict(v.partition("=")[::2] for v in variant),
            },
        )
    if figure:
        from stamp_deploy.evaluate.figures import alignment_figure
        from stamp_deploy.world.preview import save_figure

        pick = max(range(len(scenes)), key=lambda i: (min(scenes[i].num_agents, len(run.models)), -i))
        save_figure(alignment_figure(run.setting, scenes[pick], pick), figure)
        console.print(f"wrote {figure} (scene index {pick})")


@app.command()
@clean_errors
def robust(
    fits: Optional[Path] = typer.Option(
        None, "--fits", help="Folder with one `stamp fit-adapter` output per agent (default exports/fits/protocol)."
    ),
    agents: List[str] = typer.Option([], "--agent", help="Agents of the setting (default: the zoo's four)."),
    fault: List[str] = typer.Option(
        [],
        "--fault",
        help="A fault: a built-in name (noise, amplify, zeros, stale, replay, shift, wrong-pose, pgd; "
        "sign-flip, double, level-offset, channel-tilt, permute, mirror, fabricate, crowd, delete, shift-3, "
        "header-3m, heading-20, silent), 'all' for every built-in, or package.module:factory (see "
        "stamp_deploy.evaluate.faults); default: the first eight built-ins.",
    ),
    faulty: List[str] = typer.Option(
        [], "--faulty", help="The sender types made faulty in turn (default: every agent)."
    ),
    split: str = typer.Option("test", help="Split to evaluate on."),
    samples: Optional[int] = typer.Option(None, help="Evaluate on the first N scenes only."),
    noise: List[float] = typer.Option([0.0, 0.4], "--noise", help="Pose-noise sigma(s)."),
    guard_scenes: Optional[int] = typer.Option(
        None,
        "--guard-scenes",
        min=1,
        help="Validation scenes each ego's guard is calibrated on (default: as its pack's export does).",
    ),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="Write the tables as markdown."),
    decisions: Optional[Path] = typer.Option(
        None, "--decisions", help="Write every guard decision, one JSON line per message (fault, reason, scores)."
    ),
    results: Optional[Path] = typer.Option(None, "--results", help=RESULTS_HELP),
    checkpoint: Optional[Path] = typer.Option(
        None,
        "--checkpoint",
        help="Keep the state after every scene in this file; "
        "the same command continues an interrupted run from it (with --samples "
        "equal to the scenes it holds: their result at once).",
    ),
    plot: Optional[Path] = typer.Option(
        None, "--plot", help="Draw detection and worst harm against the perfect defender per corruption family (PNG)."
    ),
) -> None:
    """Faulty and malicious senders: non-collab vs. STAMP vs. STAMP + guard vs. a perfect defender, per faulty sender
    type, fault, ego and noise."""
    from stamp_deploy.evaluate.robust import evaluate_robust, robust_checks, robust_markdown, robust_setting

    say = lambda m: console.print(m, highlight=False)  # noqa: E731
    rs = robust_setting(
        fits=fits,
        agents=agents,
        faults=fault,
        faulty=faulty,
        root=root,
        seed=seed,
        **({} if guard_scenes is None else {"guard_scenes": guard_scenes}),
        say=say,
    )
    scenes = split_scenes(split, samples, root=root, seed=seed)
    with progress_bar("robustness evaluation", len(scenes)) as advance:
        log = [] if decisions else None
        result = evaluate_robust(rs, scenes, sigmas=noise, seed=seed, progress=advance, log=log, checkpoint=checkpoint)
    if decisions:
        import json

        write_text(decisions, "".join(json.dumps(r) + "\n" for r in log))
    metrics = {n: m.main_metric for n, m in rs.setting.agents.items()}
    text = robust_markdown(result, metrics, title=f"Faulty senders on {split} ({len(scenes)} scenes)")
    checks = robust_checks(result, metrics)
    console.print(text)
    console.print(f"checks: {checks}", highlight=False)
    if markdown:
        write_text(markdown, text + "\n")
    write_results(results, "robust" if seed == 0 else f"robust-seed{seed}", text)  # a world of its own
    if plot:
        from stamp_deploy.evaluate.robust import robust_figure
        from stamp_deploy.world.preview import save_figure

        save_figure(robust_figure(result), plot)
        console.print(f"wrote {plot}")
    if json_out:
        write_json(
            json_out,
            {
                "split": split,
                "scenes": len(scenes),
                "faults": list(rs.faults),
                "faulty": rs.faulty,
                "main_metrics": metrics,
                "results": result,
                "checks": checks,
                "guards": {n: g.profile.to_dict() for n, g in rs.guards.items()},
            },
        )


def _runtime_summary(run, result: dict, budget_kb: Optional[float]) -> None:
    """How far STAMP through onnxruntime is from the torch row, and how the wire messages were encoded."""
    from collections import Counter

    from stamp_deploy.evaluate.report import row_difference

    pairs = [("STAMP", "STAMP (onnxruntime)")] if "STAMP" in run.rows else []
    pairs += [
        (f"STAMP ({label})", f"STAMP (onnxruntime, {label})")
        for label in ("motion compensated", "pose corrected")
        if f"onnxruntime, {label}" in run.variants
    ]
    for torch_row, runtime_row in pairs:
        d = row_difference(result, torch_row, runtime_row)
        console.print(
            f"{runtime_row} vs {torch_row}: largest metric difference {d['max_abs_difference']:.4f} ({d['where']})",
            highlight=False,
        )
    log, wire = run.wire_log, run.variants["onnxruntime"].codec
    if log:
        chosen = ", ".join(f"{c} x{n}" for c, n in Counter(e.codec for e in log).items())
        console.print(
            f"wire messages ({wire}"
            + (f", budget {budget_kb:g} KB" if budget_kb else "")
            + f"): {len(log)} sent as {chosen}; "
            f"{sum(e.bytes for e in log) / len(log):,.0f} bytes and {100 * sum(e.density for e in log) / len(log):.1f} % "
            "of the cells per message on average",
            highlight=False,
        )
