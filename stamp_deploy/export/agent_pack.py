"""``stamp export-agent``: a zoo agent's fusion layer and decoder -> an agent pack.

The agent pack (:mod:`stamp_deploy.pack.agent_manifest`) lets a vehicle run
its own fusion and decoder in onnxruntime next to its group packs: the graph
takes one scene's features, already in the ego's frame (ego first, agents
out of range left out), and returns the head's raw outputs. It is exported
for a dynamic number of agents and checked at export against torch on real
test scenes (collaborative and ego alone); ``stamp verify`` replays them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import onnx
import torch
from safetensors.numpy import load_file
from torch import nn

from ..atomic import atomic_dir, sha256_file, write_bytes, write_text
from ..cfa.cache import model_digest
from ..cfa.job import fit_dir_name
from ..pack.agent_manifest import AgentManifest
from ..pack.integrity import graph_io
from ..pack.io import AGENT_INPUT, AGENT_MODEL, AGENTS_AXIS
from ..pack.manifest import MANIFEST, PackError
from ..runtime.sessions import new_session
from ..world.dataset import first_scenes
from ..world.loader import collate_scenes
from ..zoo.resolve import resolve_agent
from .onnx_graph import OPSET, count_parameters, export_module
from .parity import FP32_ATOL, difference
from .write import GOLDEN_FILE, check_pack_name, created_now, save_golden, tool_versions

__all__ = [
    "FusionDecoder",
    "AGENTS_ROOT",
    "AgentGraph",
    "make_agent_pack",
    "check_agent_graph",
    "write_agent_pack",
    "export_agent_pack",
    "ensure_agent_pack",
    "agent_parity_report",
    "agent_pack_current",
    "scene_input",
]

AGENTS_ROOT = Path("exports") / "agents"


class FusionDecoder(nn.Module):
    """U then D of one agent model for one scene: ``(agents, C, H, W) -> tuple of head outputs``."""

    def __init__(self, agent, output_names: list[str]):
        super().__init__()
        self.fusion, self.head, self.output_names = agent.fusion, agent.head, list(output_names)

    def forward(self, features: torch.Tensor):
        out = self.head(self.fusion(features, None))
        return tuple(out[k] for k in self.output_names)


def _check_exportable(agent, ref: str) -> None:
    for part in ("fusion", "head", "to_ego"):
        if not hasattr(agent, part):
            raise ValueError(
                f"{ref}: export-agent needs a zoo-style AgentModel (with .fusion, .head and .to_ego); "
                f"this model has no {part!r}. Its fusion and decoder are yours to export."
            )


@torch.no_grad()
def scene_input(agent, scene) -> tuple[np.ndarray, np.ndarray]:
    """(features in the ego frame of the CAVs in range, ego first; the ego alone) for one scene, all CAVs running ``agent``."""
    batch = collate_scenes([scene])
    warped = agent.to_ego(agent.encode(batch), batch)
    keep = agent.in_range(batch.lidar_pose.numpy(), batch.record_len).numpy()
    x = warped[torch.from_numpy(keep)].numpy()
    return x, x[:1]


@torch.no_grad()
def _torch_outputs(agent, names: list[str], x: np.ndarray) -> list[np.ndarray]:
    out = agent.decode(agent.fusion(torch.from_numpy(x), None))
    return [out[k].numpy() for k in names]


def _replay(sess, golden: dict[str, np.ndarray], names: list[str], samples: int, label: str) -> dict:
    """onnxruntime on each golden input against its recorded torch outputs: ``{"LABELi (n agents) output": difference}``."""
    checks = {}
    for i in range(samples):
        x = golden[f"sample{i}.{AGENT_INPUT}"]
        for k, got in zip(names, sess.run(None, {AGENT_INPUT: x})):
            checks[f"{label}{i} ({len(x)} agents) {k}"] = difference(golden[f"sample{i}.{k}"], got)
    return checks


@dataclass
class AgentGraph:
    """What making an agent pack gives: the ONNX graph and golden samples (inputs with their torch outputs);
    checking adds ``checks``."""

    graph: onnx.ModelProto
    blob: bytes
    names: list[str]  # the head's outputs, in the graph's order
    golden: dict[str, np.ndarray]
    samples: int
    golden_split: str
    checks: dict | None = None


def make_agent_pack(
    agent, scenes: Sequence, stage: Callable[[str], None] | None = None, golden_split: str = "test"
) -> AgentGraph:
    """``agent``'s fusion + decoder in ONNX, and golden samples from ``scenes`` (each collaborative and ego alone)."""
    inputs = [x for scene in scenes for x in scene_input(agent, scene)]
    with torch.no_grad():
        names = list(agent.decode(agent.fusion(torch.from_numpy(inputs[0]), None)))
    (stage or (lambda msg: None))("exporting fusion + decoder to ONNX")
    example = torch.from_numpy(inputs[0] if len(inputs[0]) > 1 else np.repeat(inputs[0], 2, axis=0))
    graph = export_module(
        FusionDecoder(agent, names), example, AGENT_INPUT, names, axis=AGENTS_AXIS.name, max_axis=AGENTS_AXIS.max
    )
    golden: dict[str, np.ndarray] = {}
    for i, x in enumerate(inputs):
        golden[f"sample{i}.{AGENT_INPUT}"] = x
        golden.update({f"sample{i}.{k}": r for k, r in zip(names, _torch_outputs(agent, names, x))})
    return AgentGraph(graph, graph.SerializeToString(), names, golden, len(inputs), golden_split)


def check_agent_graph(made: AgentGraph, agent_ref: str) -> dict:
    """onnxruntime against torch on the golden samples, recorded in ``made.checks`` and returned;
    :class:`PackError` beyond the fp32 tolerance."""
    checks = _replay(new_session(made.blob), made.golden, made.names, made.samples, "sample")
    worst = max(d["max_abs"] for d in checks.values())
    if worst > FP32_ATOL:
        raise PackError(
            f"{agent_ref}: onnxruntime differs from torch by {worst:.2e} (> {FP32_ATOL}) on the golden samples"
        )
    made.checks = checks
    return checks


def _agent_manifest_data(name: str, agent_ref: str, agent, made: AgentGraph, files: dict[str, str]) -> dict:
    iname, idtype, ishape = graph_io(made.graph.graph.input[0])
    outputs = [dict(zip(("name", "dtype", "shape"), graph_io(vi))) for vi in made.graph.graph.output]
    return {
        "schema_version": 1,
        "kind": "agent",
        "name": name,
        "created": created_now(),
        "agent": {
            "ref": agent_ref,
            "model_sha256": model_digest(agent),
            "feature_spec": agent.feature_spec.to_dict(),
            "task": getattr(agent, "task", None),
            "main_metric": agent.main_metric,
        },
        "model": {
            "file": AGENT_MODEL,
            "sha256": files[AGENT_MODEL],
            "size_bytes": len(made.blob),
            "opset": OPSET,
            "input": {"name": iname, "dtype": idtype, "shape": ishape},
            "outputs": outputs,
            "max_agents": AGENTS_AXIS.max,
            "num_parameters": count_parameters(made.graph),
        },
        "files": files,
        "golden": {"file": GOLDEN_FILE, "samples": made.samples, "split": made.golden_split},
        "parity": {"tolerance": f"max_abs <= {FP32_ATOL}", "checks": made.checks},
        "tools": tool_versions(),
    }


def write_agent_pack(
    out_dir: str | Path, name: str, agent_ref: str, agent, made: AgentGraph, stage: Callable[[str], None] | None = None
) -> AgentManifest:
    """The agent pack folder ``out_dir`` of a checked ``made``; returns its (validated) manifest."""
    check_pack_name(name)
    if made.checks is None:
        raise PackError(
            f"{name}: the agent graph was not checked against torch (export.agent_pack.check_agent_graph); not writing it"
        )
    with atomic_dir(out_dir) as tmp:
        (stage or (lambda msg: None))("writing the agent pack")
        write_bytes(tmp / AGENT_MODEL, made.blob)
        save_golden(tmp / GOLDEN_FILE, made.golden)
        files = {AGENT_MODEL: sha256_file(tmp / AGENT_MODEL), GOLDEN_FILE: sha256_file(tmp / GOLDEN_FILE)}
        manifest = AgentManifest.model_validate(_agent_manifest_data(name, agent_ref, agent, made, files))
        write_text(tmp / MANIFEST, manifest.to_json())
    return manifest


def export_agent_pack(
    agent_ref: str,
    out_dir: str | Path | None = None,
    name: str | None = None,
    golden_scenes: int = 1,
    root: str | Path | None = None,
    seed: int = 0,
    zoo=None,
    stage: Callable[[str], None] | None = None,
) -> AgentManifest:
    """Export ``agent_ref``'s fusion + decoder to ``out_dir`` (default ``exports/agents/NAME``); returns the manifest.

    The golden samples come from the embedded world's test split (``root``,
    ``seed``; generated where missing). Fails (writing nothing) when
    onnxruntime differs from torch by more than the fp32 tolerance on any
    golden input."""
    stage = stage or (lambda msg: None)
    agent = resolve_agent(agent_ref, zoo).eval()
    _check_exportable(agent, agent_ref)
    name = check_pack_name(name or fit_dir_name(agent_ref))
    out_dir = Path(out_dir) if out_dir is not None else AGENTS_ROOT / name
    stage("golden samples from the test split")
    made = make_agent_pack(agent, first_scenes("test", golden_scenes, root, seed), stage)
    stage("checking onnxruntime against torch")
    check_agent_graph(made, agent_ref)
    return write_agent_pack(out_dir, name, agent_ref, agent, made, stage)


def ensure_agent_pack(
    agent_ref: str,
    agent,
    agents_root: str | Path | None = None,
    root=None,
    seed: int = 0,
    say: Callable[[str], None] | None = None,
) -> Path:
    """``agents_root/NAME`` (default ``exports/agents``): ``agent``'s agent pack, exported first when missing or
    made from other weights (told to ``say``)."""
    pack_dir = Path(agents_root or AGENTS_ROOT) / Path(agent_ref).name
    if not agent_pack_current(pack_dir, agent):
        (say or (lambda msg: None))(f"exporting {agent_ref}'s fusion + decoder -> {pack_dir}")
        export_agent_pack(agent_ref, pack_dir, root=root, seed=seed)
    return pack_dir


@torch.no_grad()
def agent_parity_report(
    pack_dir: str | Path, manifest: AgentManifest, agent_counts=(1, 3), seed: int = 0, zoo=None
) -> dict:
    """What ``stamp verify`` reports for an agent pack: the golden samples replayed, and, when the
    pack's agent resolves to the same weights, the torch model against onnxruntime on random scenes."""
    pack_dir = Path(pack_dir)
    m = manifest.model
    sess = new_session(pack_dir / m.file)
    golden = load_file(str(pack_dir / manifest.golden.file))
    names = [o.name for o in m.outputs]
    checks = _replay(sess, golden, names, manifest.golden.samples, "golden ")
    torch_note = None
    try:
        agent = resolve_agent(manifest.agent.ref, zoo).eval()
    except Exception as exc:  # the user's factory may not be importable here; the golden replay still holds
        torch_note = f"torch model {manifest.agent.ref!r} not available ({str(exc).splitlines()[0][:120]})"
    else:
        if model_digest(agent) != manifest.agent.model_sha256:
            torch_note = f"torch model {manifest.agent.ref!r} has other weights than the pack was exported from"
        else:
            rng = np.random.default_rng(seed)
            for n in agent_counts:
                x = rng.standard_normal((n, *m.input.shape[1:]), dtype=np.float32)
                x[1:, :, : x.shape[2] // 3] = 0  # neighbours' uncovered area, as after warping
                for k, r, g in zip(names, _torch_outputs(agent, names, x), sess.run(None, {AGENT_INPUT: x})):
                    checks[f"random {n} agents {k}"] = difference(r, g)
    ok = True
    for d in checks.values():
        d["ok"] = d["max_abs"] <= FP32_ATOL
        ok &= d["ok"]
    return {
        "ok": ok,
        "tolerance": f"max_abs <= {FP32_ATOL}",
        "checks": checks,
        "torch": torch_note or "rebuilt from the zoo",
    }


def agent_pack_current(pack_dir: str | Path, agent) -> bool:
    """The agent pack exists and was exported from exactly ``agent``'s weights."""
    from ..pack.manifest import load_manifest

    try:
        m = load_manifest(pack_dir, AgentManifest)
    except PackError:
        return False
    return m.agent.model_sha256 == model_digest(agent)
