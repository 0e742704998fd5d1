"""``stamp demo``: the whole product on the embedded world, end to end, in minutes.

1. fit an adapter/reverter pair for each zoo agent against the zoo protocol,
   each with the recipe the project deploys (the shipped plan ``table3``,
   :func:`~stamp_deploy.cfa.plan.deployed_recipes`) on a quick schedule: few
   scenes and epochs (``stamp fit-adapter --plan table3`` fits the real ones);
2. export each pair as a pack, and each agent's fusion + decoder as an agent
   pack, and verify them (integrity and torch/ONNX parity);
3. start one engine per agent (a vehicle holding its pack) and ``stamp serve``
   on 127.0.0.1 for one of them, and check a real KServe v2 client against it;
4. run the heterogeneous evaluation with STAMP through onnxruntime (adapters,
   real wire messages, reverters, the agents' fusion and decoders; only the
   sensor encoders and the decoding of boxes and maps stay in torch) next to
   the torch rows; write the table and the figure.

Everything goes to ``out`` (default ``exports/demo``); nothing else is touched.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

import numpy as np

from .atomic import write_json, write_text
from .cfa.fit import FitRecipe
from .cfa.job import fit_adapter, fit_dir_name, load_pair
from .cfa.plan import deployed_recipes
from .evaluate.hetero import HeteroSetting, evaluate_hetero
from .evaluate.packs import engines_for
from .evaluate.report import hetero_markdown, row_difference
from .export.agent_pack import agent_parity_report
from .export.guard_profile import GUARD_SCENES
from .export.parity import parity_report
from .pack.integrity import require_intact
from .world.dataset import first_scenes
from .zoo.registry import load_card, load_model, setting_agents

__all__ = ["run_demo", "RUNTIME_ROW"]

RUNTIME_ROW = "onnxruntime, fp16 wire"  # packs, wire messages and the agents' fusion + decoders in onnxruntime


def _client_check(engine, pack_name: str) -> dict:
    """Serve one vehicle's engine on 127.0.0.1 and infer through a stock KServe v2 client when installed."""
    from .serve import StampServer

    pack = engine.pack(pack_name)
    entry = pack.entries["adapter"]
    x = np.random.default_rng(0).standard_normal((1, *entry.input.shape[1:]), dtype=np.float32)
    local = engine.run(pack_name, "adapter", x)
    with StampServer(engine, host="127.0.0.1", http_port=0, grpc_port=None) as server:
        try:
            import tritonclient.http as http
        except ImportError:  # the demo needs no test dependency; fall back to the protocol by hand
            import json
            import urllib.request

            body = json.dumps(
                {
                    "inputs": [
                        {
                            "name": entry.input.name,
                            "shape": list(x.shape),
                            "datatype": "FP32",
                            "data": x.ravel().tolist(),
                        }
                    ]
                }
            ).encode()
            req = urllib.request.Request(
                f"{server.url}/v2/models/{pack_name}.adapter/infer",
                data=body,
                method="POST",
                headers={"Content-Type": "application/json"},
            )
            with urllib.request.urlopen(req, timeout=60) as r:
                out = json.loads(r.read())["outputs"][0]
            remote = np.asarray(out["data"], dtype=np.float32).reshape(out["shape"])
            client = "urllib (JSON)"
        else:
            c = http.InferenceServerClient(url=server.url.split("://", 1)[1])
            inp = http.InferInput(entry.input.name, list(x.shape), "FP32")
            inp.set_data_from_numpy(x, binary_data=True)
            remote = c.infer(f"{pack_name}.adapter", [inp]).as_numpy(entry.output.name)
            client = "tritonclient.http (binary)"
    return {
        "url": server.url,
        "model": f"{pack_name}.adapter",
        "client": client,
        "max_abs_difference_to_in_process": float(np.abs(remote - local).max()),
    }


def _fit_pairs(
    agents,
    protocol: str,
    out: Path,
    epochs: int,
    train_samples: int,
    val_samples: int,
    root,
    seed: int,
    say: Callable[[str], None],
    stage: Callable | None,
) -> dict[str, Path]:
    """Step 1: fit each agent's pair against ``protocol`` by its deployed recipe; returns each agent's fit folder."""
    fits, recipes = {}, deployed_recipes(protocol, epochs=epochs, seed=seed)
    for name in agents:
        fits[name] = out / "fits" / fit_dir_name(name)
        recipe = recipes.get(name, FitRecipe(epochs=epochs, seed=seed))
        fit = fit_adapter(
            name, protocol, fits[name], recipe, train_samples, val_samples, root=root, seed=seed, stage=stage
        )
        v = fit["validation"]
        say(
            f"    {name}: fit {fit['wall_s']['fit']:.0f} s; protocol {v['protocol_metric_on_adapted']} on adapted, "
            f"local {v['local_metric_on_reverted']} on reverted"
        )
    return fits


def _verify_pair_pack(pack, say: Callable[[str], None]) -> dict:
    """Integrity and torch/ONNX parity of one adapter/reverter pack; raises when parity fails."""
    manifest = require_intact(pack.path)
    report = parity_report(pack.path, manifest)
    worst = max(d["max_abs"] for m in report["models"].values() for d in m["checks"].values())
    say(
        f"    {pack.name}: {'verified' if report['ok'] else 'PARITY FAILED'}, max abs difference {worst:.1e}, "
        f"adapter + reverter {manifest.models['adapter'].size_bytes + manifest.models['reverter'].size_bytes:,} bytes"
    )
    if not report["ok"]:
        raise RuntimeError(f"{pack.path}: torch/ONNX parity failed: {report}")
    return {
        "ok": report["ok"],
        "max_abs_difference": worst,
        "bytes": {k: e.size_bytes for k, e in manifest.models.items()},
    }


def _verify_agent_pack(agent, say: Callable[[str], None]) -> dict:
    """Torch/ONNX parity of one agent pack (fusion + decoder); raises when parity fails."""
    report = agent_parity_report(agent.path, agent.manifest)
    worst = max(d["max_abs"] for d in report["checks"].values())
    say(
        f"    {agent.name} (agent pack: fusion + decoder): {'verified' if report['ok'] else 'PARITY FAILED'}, "
        f"max abs difference {worst:.1e}, {agent.manifest.model.size_bytes:,} bytes"
    )
    if not report["ok"]:
        raise RuntimeError(f"{agent.path}: torch/ONNX parity failed: {report}")
    return {
        "ok": report["ok"],
        "max_abs_difference": worst,
        "bytes": {"fusion_decoder": agent.manifest.model.size_bytes},
    }


def _export_and_verify(
    agents,
    protocol: str,
    fits: dict[str, Path],
    out: Path,
    root,
    seed: int,
    say: Callable[[str], None],
    guard_scenes: int = GUARD_SCENES,
) -> tuple[dict, dict, dict]:
    """Step 2: export the packs and one engine per agent, verify them; returns (models, engines, verified)."""
    models = {n: load_model(n) for n in agents}
    engines = engines_for(
        {protocol: fits},
        out / "packs",
        root=root,
        seed=seed,
        say=lambda m: say(f"    {m}"),
        agents=models,
        agents_root=out / "agents",
        guard_scenes=guard_scenes,
    )
    verified = {}
    for engine in engines.values():
        pack = next(iter(engine.packs.values()))
        verified[pack.name] = _verify_pair_pack(pack, say)
        verified[engine.agent.name] = _verify_agent_pack(engine.agent, say)
    return models, engines, verified


def _serve_first(agents, engines: dict, say: Callable[[str], None]) -> dict:
    """Step 3: serve the first agent's pack and call it as a KServe v2 client."""
    first = agents[0]
    served = _client_check(engines[first], next(iter(engines[first].packs)))
    say(
        f"    {served['client']} -> {served['url']}/v2/models/{served['model']}: max abs difference to in-process "
        f"{served['max_abs_difference_to_in_process']:.1e}"
    )
    return served


def _evaluate(
    agents,
    protocol: str,
    fits: dict[str, Path],
    models: dict,
    engines: dict,
    scenes,
    sigmas,
    seed: int,
    stage: Callable | None,
) -> tuple[HeteroSetting, dict]:
    """Step 4: the heterogeneous evaluation with a STAMP row through onnxruntime; returns (torch setting, result)."""
    pairs = {n: load_pair(fits[n], models[n], load_card(protocol))[0] for n in agents}
    setting = HeteroSetting(models, {protocol: pairs})
    runtime = HeteroSetting(models, {protocol: pairs}, engines=engines, wire_dtype="float16")
    with stage("heterogeneous evaluation", len(scenes)) if stage else nullcontext(None) as advance:
        result = evaluate_hetero(
            setting, scenes, sigmas=sigmas, seed=seed, progress=advance, variants={RUNTIME_ROW: runtime}
        )
    return setting, result


def _write_table_and_figure(
    result: dict,
    models: dict,
    setting: HeteroSetting,
    scenes,
    agents,
    out: Path,
    test_samples: int,
    train_samples: int,
    epochs: int,
) -> tuple[str, dict]:
    """The heterogeneous table (markdown) and the alignment figure (PNG) in ``out``; returns (table, main metrics)."""
    metrics = {n: m.main_metric for n, m in models.items()}
    table = hetero_markdown(
        result,
        metrics,
        title=f"stamp demo: heterogeneous collaboration on {test_samples} test scenes "
        f"(quick pairs: {train_samples} scenes, {epochs} epochs)",
    )
    write_text(out / "hetero.md", table + "\n")
    from .evaluate.figures import alignment_figure
    from .world.preview import save_figure

    pick = max(range(len(scenes)), key=lambda i: (min(scenes[i].num_agents, len(agents)), -i))
    save_figure(alignment_figure(setting, scenes[pick], pick), out / "alignment.png")
    return table, metrics


def run_demo(
    out: str | Path = Path("exports") / "demo",
    train_samples: int = 32,
    val_samples: int = 8,
    epochs: int = 3,
    test_samples: int = 40,
    sigmas=(0.0, 0.4),
    root: str | Path | None = None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
    stage: Callable | None = None,
    guard_scenes: int = GUARD_SCENES,
) -> dict:
    """Run the demo; returns its summary (also written to ``out/demo.json``). ``guard_scenes``: the validation
    scenes each pack's guard is calibrated on."""
    say = say or (lambda msg: None)
    out = Path(out)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    protocol = "protocol"
    load_card(protocol)  # a clear error now if the zoo is missing
    agents = setting_agents()
    scenes = first_scenes("test", test_samples, root, seed)

    say(
        f"1/4 fitting {len(agents)} pairs against {protocol} by the deployed recipes ({train_samples} scenes, {epochs} epochs each)"
    )
    fits = _fit_pairs(agents, protocol, out, epochs, train_samples, val_samples, root, seed, say, stage)
    timings["fit"] = time.perf_counter() - t0

    say("2/4 exporting and verifying the packs")
    t = time.perf_counter()
    models, engines, verified = _export_and_verify(agents, protocol, fits, out, root, seed, say, guard_scenes)
    timings["export_verify"] = time.perf_counter() - t

    say("3/4 serving one vehicle's pack on 127.0.0.1 and calling it as a KServe v2 client")
    served = _serve_first(agents, engines, say)

    say(f"4/4 heterogeneous evaluation on {test_samples} test scenes, STAMP through onnxruntime and wire messages")
    t = time.perf_counter()
    setting, result = _evaluate(agents, protocol, fits, models, engines, scenes, sigmas, seed, stage)
    timings["evaluate"] = time.perf_counter() - t
    runtime_vs_torch = row_difference(result, "STAMP", f"STAMP ({RUNTIME_ROW})")
    say(
        f"    STAMP through onnxruntime vs torch: largest metric difference {runtime_vs_torch['max_abs_difference']:.4f} "
        f"({runtime_vs_torch['where']})"
    )
    table, metrics = _write_table_and_figure(
        result, models, setting, scenes, agents, out, test_samples, train_samples, epochs
    )
    timings["total"] = time.perf_counter() - t0
    summary = {
        "out": str(out),
        "agents": agents,
        "protocol": protocol,
        "fits": {k: str(v) for k, v in fits.items()},
        "packs": verified,
        "served": served,
        "runtime_vs_torch": runtime_vs_torch,
        "results": result,
        "main_metrics": metrics,
        "wall_s": {k: round(v, 1) for k, v in timings.items()},
    }
    write_json(out / "demo.json", summary)
    return {**summary, "table": table}
