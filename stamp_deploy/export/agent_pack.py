"""``stamp export-agent``: a zoo agent's fusion layer and decoder -> an agent pack.

The agent pack (:mod:`stamp_deploy.pack.agent_manifest`) lets a vehicle run
its own fusion and decoder in onnxruntime next to its group packs: the graph
takes one scene's features, already in the ego's frame (ego first, agents
out of range left out), and returns the head's raw outputs. It is exported
for a dynamic number of agents and checked at export against torch on real
test scenes (collaborative and ego alone); ``stamp verify`` replays them.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import onnxruntime
import torch
from safetensors.numpy import load_file, save_file
from torch import nn

from .. import __version__
from ..atomic import atomic_dir, sha256_file, write_bytes, write_text
from ..cfa.cache import model_digest
from ..cfa.job import fit_dir_name
from ..models.resolve import resolve_agent
from ..pack.agent_manifest import AGENT_INPUT, AGENT_MODEL, AgentManifest
from ..pack.integrity import graph_io
from ..pack.manifest import MANIFEST, PACK_NAME, PackError
from ..runtime.sessions import new_session
from ..world.dataset import SceneShards, default_dataset, generate_split
from ..world.loader import collate_scenes
from ..world.simulate import WorldConfig
from .onnx_graph import OPSET, count_parameters, export_module
from .parity import FP32_ATOL, difference

__all__ = ["FusionDecoder", "AGENTS_ROOT", "export_agent_pack", "agent_parity_report", "agent_pack_current", "scene_input"]

AGENTS_ROOT = Path("exports") / "agents"
GOLDEN_FILE = "golden.safetensors"
MAX_AGENTS = 64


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
            raise ValueError(f"{ref}: export-agent needs a zoo-style AgentModel (with .fusion, .head and .to_ego); "
                             f"this model has no {part!r}. Its fusion and decoder are yours to export.")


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

    Fails (writing nothing) when onnxruntime differs from torch by more than
    the fp32 tolerance on any golden input."""
    stage = stage or (lambda msg: None)
    agent = resolve_agent(agent_ref, zoo).eval()
    _check_exportable(agent, agent_ref)
    name = name or fit_dir_name(agent_ref)
    if not PACK_NAME.match(name):
        raise PackError(f"pack name {name!r}: use letters, digits, '_', '.', '-' (at most 128)")
    out_dir = Path(out_dir) if out_dir is not None else AGENTS_ROOT / name

    stage("golden samples from the test split")
    data = default_dataset(root, seed)
    generate_split(data, "test", golden_scenes, WorldConfig(), seed=seed, workers=2)
    scenes = SceneShards(data, "test")[:golden_scenes]
    inputs = [x for scene in scenes for x in scene_input(agent, scene)]
    spec = agent.feature_spec
    with torch.no_grad():
        names = list(agent.decode(agent.fusion(torch.from_numpy(inputs[0]), None)))

    stage("exporting fusion + decoder to ONNX")
    example = torch.from_numpy(inputs[0] if len(inputs[0]) > 1 else np.repeat(inputs[0], 2, axis=0))
    graph = export_module(FusionDecoder(agent, names), example, AGENT_INPUT, names, axis="agents", max_axis=MAX_AGENTS)
    blob = graph.SerializeToString()

    stage("checking onnxruntime against torch")
    sess = new_session(blob)
    golden: dict[str, np.ndarray] = {}
    checks = {}
    for i, x in enumerate(inputs):
        ref = _torch_outputs(agent, names, x)
        got = sess.run(None, {AGENT_INPUT: x})
        golden[f"sample{i}.{AGENT_INPUT}"] = x
        for k, r, g in zip(names, ref, got):
            golden[f"sample{i}.{k}"] = r
            checks[f"sample{i} ({len(x)} agents) {k}"] = difference(r, g)
    worst = max(d["max_abs"] for d in checks.values())
    if worst > FP32_ATOL:
        raise PackError(f"{agent_ref}: onnxruntime differs from torch by {worst:.2e} (> {FP32_ATOL}) on the golden samples")

    outputs = []
    for vi in graph.graph.output:
        oname, dtype, shape = graph_io(vi)
        outputs.append({"name": oname, "dtype": dtype, "shape": shape})
    iname, idtype, ishape = graph_io(graph.graph.input[0])
    with atomic_dir(out_dir) as tmp:
        stage("writing the agent pack")
        write_bytes(tmp / AGENT_MODEL, blob)
        save_file({k: np.ascontiguousarray(v) for k, v in golden.items()}, str(tmp / GOLDEN_FILE))
        files = {AGENT_MODEL: sha256_file(tmp / AGENT_MODEL), GOLDEN_FILE: sha256_file(tmp / GOLDEN_FILE)}
        manifest = AgentManifest.model_validate({
            "schema_version": 1,
            "kind": "agent",
            "name": name,
            "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "agent": {"ref": agent_ref, "model_sha256": model_digest(agent), "feature_spec": spec.to_dict(),
                      "task": getattr(agent, "task", None), "main_metric": agent.main_metric},
            "model": {"file": AGENT_MODEL, "sha256": files[AGENT_MODEL], "size_bytes": len(blob), "opset": OPSET,
                      "input": {"name": iname, "dtype": idtype, "shape": ishape}, "outputs": outputs,
                      "max_agents": MAX_AGENTS, "num_parameters": count_parameters(graph)},
            "files": files,
            "golden": {"file": GOLDEN_FILE, "samples": len(inputs), "split": "test"},
            "parity": {"tolerance": f"max_abs <= {FP32_ATOL}", "checks": checks},
            "tools": {"stamp": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
                      "onnxruntime": onnxruntime.__version__},
        })
        write_text(tmp / MANIFEST, manifest.to_json())
    return manifest


@torch.no_grad()
def agent_parity_report(pack_dir: str | Path, manifest: AgentManifest, agent_counts=(1, 3), seed: int = 0, zoo=None) -> dict:
    """What ``stamp verify`` reports for an agent pack: the golden samples replayed, and, when the
    pack's agent resolves to the same weights, the torch model against onnxruntime on random scenes."""
    pack_dir = Path(pack_dir)
    m = manifest.model
    sess = new_session(pack_dir / m.file)
    golden = load_file(str(pack_dir / manifest.golden.file))
    names = [o.name for o in m.outputs]
    checks = {}
    for i in range(manifest.golden.samples):
        x = golden[f"sample{i}.{AGENT_INPUT}"]
        for k, g in zip(names, sess.run(None, {AGENT_INPUT: x})):
            checks[f"golden {i} ({len(x)} agents) {k}"] = difference(golden[f"sample{i}.{k}"], g)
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
    return {"ok": ok, "tolerance": f"max_abs <= {FP32_ATOL}", "checks": checks, "torch": torch_note or "rebuilt from the zoo"}


def agent_pack_current(pack_dir: str | Path, agent) -> bool:
    """The agent pack exists and was exported from exactly ``agent``'s weights."""
    from ..pack.manifest import load_manifest

    try:
        m = load_manifest(pack_dir, AgentManifest)
    except PackError:
        return False
    return m.agent.model_sha256 == model_digest(agent)
