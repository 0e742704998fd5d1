"""`stamp eval ...`: run models over a split and report their metrics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

from stamp_deploy.atomic import write_json, write_text

from .errors import clean_errors
from .progress import progress_bar

app = typer.Typer(help="Evaluate models on the simulated world (non-collaborative and collaborative, with pose noise).",
                  no_args_is_help=True)
console = Console()


@app.command()
@clean_errors
def agent(
    ref: str = typer.Argument(..., help="Zoo entry, or package.module:factory for your own model."),
    split: str = typer.Option("test", help="Split to evaluate on."),
    samples: Optional[int] = typer.Option(None, help="Evaluate on the first N scenes only."),
    noise: List[float] = typer.Option([0.0, 0.2, 0.4], "--noise", help="Pose-noise sigma(s): metres on x, y and degrees on yaw."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    neighbour: Optional[str] = typer.Option(None, help="Also let the other CAVs run this model and fuse its raw, resized features (no alignment)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the metrics as JSON."),
) -> None:
    """One agent model as ego of every scene: non-collaborative, with homogeneous collaboration,
    and optionally with a different neighbour model whose features are not aligned."""
    from stamp_deploy.evaluate.runner import evaluate_model
    from stamp_deploy.models.resolve import resolve_agent
    from stamp_deploy.world.dataset import SceneShards, default_dataset

    model = resolve_agent(ref)
    other = resolve_agent(neighbour) if neighbour else None
    scenes = SceneShards(default_dataset(root, seed), split)
    scenes = scenes[: samples or len(scenes)]
    rows = {}
    with progress_bar(f"evaluating {ref}", len(scenes) * (1 + len(noise) * (2 if other else 1))) as advance:
        rows["non-collaborative"] = evaluate_model(model, scenes, collaborate=False, progress=advance)
        for sigma in noise:
            rows[f"collaborative sigma={sigma}"] = evaluate_model(model, scenes, collaborate=True, sigma=sigma, seed=seed, progress=advance)
        for sigma in noise if other else ():
            rows[f"with {neighbour} unaligned sigma={sigma}"] = evaluate_model(
                model, scenes, collaborate=True, sigma=sigma, seed=seed, progress=advance, neighbour_model=other)
    keys = [k for k in rows["non-collaborative"] if not k.startswith("num_")]
    table = Table(title=f"{ref} on {split} ({len(scenes)} scenes); main metric {model.main_metric}")
    table.add_column("setting")
    for k in keys:
        table.add_column(k, justify="right")
    for name, r in rows.items():
        table.add_row(name, *[f"{r[k]:.3f}" for k in keys])
    console.print(table)
    if json_out:
        write_json(json_out, {"model": ref, "neighbour": neighbour, "split": split, "scenes": len(scenes),
                              "main_metric": model.main_metric, "results": rows})


def _fitted_pairs(fits: Path, names: list[str], models: dict):
    """({agent: pair}, {protocol name: card}) from FITS/<agent>/, each checked against the current weights."""
    from stamp_deploy.cfa.job import fit_dir_name, load_pair
    from stamp_deploy.zoo.registry import load_card

    pairs, protocols = {}, {}
    for n in names:
        fit_json = fits / fit_dir_name(n) / "fit.json"
        if not fit_json.exists():
            raise FileNotFoundError(f"{fit_json}: no fit for agent {n} (make it with `stamp fit-adapter {n} --out {fit_json.parent}`)")
        name = json.loads(fit_json.read_text()).get("protocol", {}).get("name", "protocol")
        protocols.setdefault(name, load_card(name))
        pairs[n] = load_pair(fit_json.parent, models[n], protocols[name])[0]
    return pairs, protocols


@app.command()
@clean_errors
def hetero(
    fits: Optional[Path] = typer.Option(None, "--fits", help="Folder with one `stamp fit-adapter` output per agent, FITS/<agent>/fit.json "
                                        "(default exports/fits/protocol)."),
    groups: Optional[Path] = typer.Option(None, "--groups", help="Groups file: who collaborates with whom, through which pairs."),
    agents: List[str] = typer.Option([], "--agent", help="Agents of the setting (they run on the CAVs): zoo names or "
                                     "package.module:factory (default: the zoo's four agents)."),
    egos: List[str] = typer.Option([], "--ego", help="Agents scored as ego, among --agent (default: all of them)."),
    setting: List[str] = typer.Option([], "--setting", help="Rows to compute: non-collab, 'collab w/o CFA', STAMP (default: all)."),
    variant: List[str] = typer.Option([], "--variant", help="LABEL=FITS: an extra row 'STAMP (LABEL)' with the pairs in FITS "
                                      "(e.g. a loss ablation), evaluated in the same pass."),
    split: str = typer.Option("test", help="Split to evaluate on."),
    samples: Optional[int] = typer.Option(None, help="Evaluate on the first N scenes only."),
    noise: List[float] = typer.Option([0.0, 0.2, 0.4], "--noise", help="Pose-noise sigma(s)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (also seeds the pose noise)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="Write the table as markdown."),
    figure: Optional[Path] = typer.Option(None, "--figure", help="PNG of fused features and outputs before/after alignment for one scene."),
    runtime: Optional[Path] = typer.Option(None, "--runtime", help="Also run STAMP through onnxruntime: packs in this folder "
                                           "(GROUP--AGENT, exported from the pairs when missing or stale), one engine per agent, "
                                           "real wire messages; adds the row 'STAMP (onnxruntime)'."),
    agent_packs: Path = typer.Option(Path("exports/agents"), "--agent-packs", help="With --runtime: the zoo agents' fusion + "
                                     "decoder packs (exported here when missing or stale), so their fusion and decoders run "
                                     "in onnxruntime too."),
    wire: str = typer.Option("fp32", "--wire", help="Codec of the wire messages with --runtime: fp32, fp16, int8, sparse-fp16, "
                             "sparse-int8, sparse-fp32 or auto (float32/float16 are fp32/fp16)."),
    budget_kb: Optional[float] = typer.Option(None, "--budget-kb", help="With --runtime: bytes per message at most (KB of 1000 bytes); "
                                              "each sender's engine sends the densest encoding of --wire that fits."),
) -> None:
    """The paper's heterogeneous table: non-collab vs. collab w/o CFA vs. STAMP, per agent and noise level."""
    from stamp_deploy.cfa.job import FITS_ROOT, fit_dir_name, load_pair
    from stamp_deploy.evaluate.hetero import SETTINGS, Group, HeteroSetting, evaluate_hetero
    from stamp_deploy.evaluate.report import hetero_markdown
    from stamp_deploy.models.resolve import resolve_agent
    from stamp_deploy.world.dataset import SceneShards, default_dataset
    from stamp_deploy.zoo.registry import load_card, setting_agents

    if fits is not None and groups is not None:
        raise ValueError("give --fits (one group of everyone) or --groups FILE, not both")
    if groups is None:
        fits = fits or FITS_ROOT / "protocol"
    unknown = [s for s in setting if s not in SETTINGS]
    if unknown:
        raise ValueError(f"--setting {unknown[0]!r}: expected one of {', '.join(SETTINGS)}")
    rows = [s for s in SETTINGS if s in setting] if setting else list(SETTINGS)
    names = agents or setting_agents()
    unknown_egos = [e for e in egos if e not in names]
    if unknown_egos:
        raise ValueError(f"--ego {unknown_egos[0]!r} is not one of the agents of the setting ({', '.join(names)})")
    models = {n: resolve_agent(n) for n in names}
    if groups is None:
        pairs, protocols = _fitted_pairs(fits, names, models)
        if len(protocols) != 1:
            raise ValueError(f"the pairs in {fits} were fitted against different protocols ({', '.join(sorted(protocols))}); use --groups")
        setting_ = HeteroSetting(models, {next(iter(protocols)): pairs})
        fit_dirs = {next(iter(protocols)): {n: fits / fit_dir_name(n) for n in names}}
    else:
        from .group import resolve_members

        gf, decisions = resolve_members(groups)
        pairs, group_list, fit_dirs = {}, [], {}
        for rule in gf.rules:
            card = load_card(rule.protocol)
            members = [a for a, (ok, _, _) in decisions[rule.name].items() if ok and a in models]
            pairs[rule.name] = {a: load_pair(decisions[rule.name][a][2], models[a], card)[0] for a in members}
            fit_dirs[rule.name] = {a: decisions[rule.name][a][2] for a in members}
            group_list.append(Group(rule.name, rule.protocol, tuple(members)))
            console.print(f"group {rule.name} ({rule.protocol}): {', '.join(members) or 'nobody'} admitted")
        setting_ = HeteroSetting(models, pairs, group_list)
    variants = {}
    for v in variant:
        label, sep, folder = v.partition("=")
        if not sep or not label or not folder:
            raise ValueError(f"--variant {v!r}: expected LABEL=FITS_FOLDER")
        variants[label] = HeteroSetting(models, {"all": _fitted_pairs(Path(folder), names, models)[0]})
    wire_log: list = []  # how each wire message was encoded (with --runtime)
    if runtime is not None:
        from stamp_deploy.evaluate.packs import engines_for
        from stamp_deploy.runtime.codecs import DTYPE_CODECS
        from stamp_deploy.runtime.compress import CHOICES

        wire = DTYPE_CODECS.get(wire, wire)
        if wire not in CHOICES:
            raise ValueError(f"--wire {wire!r}: expected one of {', '.join(CHOICES)} (or float32, float16)")
        if budget_kb is not None and not budget_kb > 0:
            raise ValueError(f"--budget-kb must be positive, got {budget_kb}")
        if (wire == "auto" or wire.startswith("sparse-")) and budget_kb is None:
            raise ValueError(f"--wire {wire} needs --budget-kb (how many bytes each message may have)")
        engines = engines_for(fit_dirs, runtime, root=root, seed=seed, say=lambda m: console.print(m, highlight=False),
                              agents=models, agents_root=agent_packs)
        variants["onnxruntime"] = HeteroSetting(models, setting_.pairs, setting_.groups, engines=engines, codec=wire,
                                                budget_bytes=None if budget_kb is None else int(budget_kb * 1000), wire_log=wire_log)
    scenes = SceneShards(default_dataset(root, seed), split)
    scenes = scenes[: samples or len(scenes)]
    with progress_bar("heterogeneous evaluation", len(scenes)) as advance:
        result = evaluate_hetero(setting_, scenes, sigmas=noise, seed=seed, progress=advance, settings=rows, variants=variants,
                                 egos=egos or None)
    metrics = {n: m.main_metric for n, m in models.items() if not egos or n in egos}
    text = hetero_markdown(result, metrics, title=f"Heterogeneous collaboration on {split} ({len(scenes)} scenes)")
    console.print(text)
    if runtime is not None and "STAMP" in rows:
        from stamp_deploy.evaluate.report import row_difference

        d = row_difference(result, "STAMP", "STAMP (onnxruntime)")
        console.print(f"STAMP through onnxruntime vs torch: largest metric difference {d['max_abs_difference']:.4f} ({d['where']})",
                      highlight=False)
    if runtime is not None and wire_log:
        from collections import Counter

        chosen = ", ".join(f"{c} x{n}" for c, n in Counter(e.codec for e in wire_log).items())
        console.print(f"wire messages ({wire}" + (f", budget {budget_kb:g} KB" if budget_kb else "") + f"): {len(wire_log)} sent as {chosen}; "
                      f"{sum(e.bytes for e in wire_log) / len(wire_log):,.0f} bytes and {100 * sum(e.density for e in wire_log) / len(wire_log):.1f} % "
                      "of the cells per message on average", highlight=False)
    if markdown:
        write_text(markdown, text + "\n")
    if json_out:
        write_json(json_out, {"split": split, "scenes": len(scenes), "settings": rows, "main_metrics": metrics, "results": result,
                              "fits": str(fits) if fits else None, "groups": str(groups) if groups else None,
                              "variants": dict(v.partition("=")[::2] for v in variant)})
    if figure:
        from stamp_deploy.evaluate.figures import alignment_figure
        from stamp_deploy.world.preview import save_figure

        pick = max(range(len(scenes)), key=lambda i: (min(scenes[i].num_agents, len(names)), -i))
        save_figure(alignment_figure(setting_, scenes[pick], pick), figure)
        console.print(f"wrote {figure} (scene index {pick})")
