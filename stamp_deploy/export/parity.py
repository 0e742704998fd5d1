"""Torch/ONNX parity of a pack: the numbers ``stamp verify`` reports.

* golden samples: the ONNX models replay the recorded torch outputs;
* rebuilt torch modules (from the pack's source weights) against onnxruntime
  on the golden inputs and on seeded random inputs at batch 1 and 2;
* the fp16 twins against the fp32 torch modules, within :data:`FP16_RTOL`;
* the downstream task metric of the fp16 twins against the fp32 pack.

Tolerances. fp32: max abs difference <= 1e-4 (reordered float sums in the
convolutions differ by ~1e-6 here). fp16-weight twins: rounding a weight to
fp16 changes it by at most 2^-11 (~4.9e-4) of its value; the error of one
output is a sum of such rounding errors over the ~7k products of a 1x1 conv
chain (mostly cancelling) and is measured at ~1e-3 of the output's range.
The bound is 1e-2 of the largest reference output magnitude (about 20x the
per-weight rounding, 10x the measured error), and the decision that matters is
checked directly: the task metric within 0.005 of the fp32 pack.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file

from ..cfa.translator import AdapterReverterPair
from ..models.train import load_weights
from ..pack.manifest import Manifest
from ..runtime.sessions import new_session

__all__ = ["FP32_ATOL", "FP16_RTOL", "TASK_TOLERANCE", "difference", "parity_report", "task_metrics"]

FP32_ATOL = 1e-4
FP16_RTOL = 1e-2
TASK_TOLERANCE = 0.005


def difference(ref: np.ndarray, out: np.ndarray) -> dict:
    """Max absolute difference, and the same relative to the reference's largest magnitude."""
    ref = ref.astype(np.float64)
    err = float(np.abs(ref - out.astype(np.float64)).max())
    scale = float(np.abs(ref).max())
    return {"max_abs": err, "max_rel": err / max(scale, 1e-12), "ref_max_abs": scale}


def rebuild_pair(pack_dir: Path, manifest: Manifest) -> AdapterReverterPair:
    pair = AdapterReverterPair.from_config(manifest.source.pair)
    load_weights(pair, pack_dir / manifest.source.file)
    return pair.eval()


def _holds(diff: dict, precision: str) -> bool:
    return diff["max_abs"] <= FP32_ATOL if precision == "fp32" else diff["max_rel"] <= FP16_RTOL


@torch.no_grad()
def parity_report(pack_dir: str | Path, manifest: Manifest, random_batches=(1, 2), seed: int = 0) -> dict:
    """``{model key: {check: {max_abs, max_rel, ok}}}`` plus ``ok`` overall."""
    pack_dir = Path(pack_dir)
    pair = rebuild_pair(pack_dir, manifest)
    golden = load_file(str(pack_dir / manifest.golden.file))
    rng = np.random.default_rng(seed)
    report: dict = {"models": {}, "ok": True}
    for key, entry in manifest.models.items():
        role = key.split(".")[0]
        module = pair.adapter if role == "adapter" else pair.reverter
        sess = new_session(pack_dir / entry.file)
        checks = {}
        x = golden[f"{role}.input"]
        out = sess.run(None, {entry.input.name: x})[0]
        checks["golden (recorded torch output)"] = difference(golden[f"{role}.output"], out)
        checks["golden (rebuilt torch)"] = difference(module(torch.from_numpy(x)).numpy(), out)
        batches = random_batches if entry.input.shape[0] == -1 else (entry.input.shape[0],)
        for b in batches:
            r = rng.standard_normal((b, *entry.input.shape[1:]), dtype=np.float32)
            checks[f"random batch {b}"] = difference(module(torch.from_numpy(r)).numpy(), sess.run(None, {entry.input.name: r})[0])
        for d in checks.values():
            d["ok"] = _holds(d, entry.precision)
            report["ok"] &= d["ok"]
        report["models"][key] = {"precision": entry.precision, "tolerance": (f"max_abs <= {FP32_ATOL}" if entry.precision == "fp32"
                                                                             else f"max_rel <= {FP16_RTOL}"), "checks": checks}
    return report


@torch.no_grad()
def task_metrics(models: dict[str, bytes | str | Path], agent, protocol, scenes) -> dict:
    """Task metrics through the ONNX adapter/reverter on ``scenes`` (each ego alone):
    the protocol's metric on adapted features and the agent's metric on reverted ones.
    ``models`` maps ``adapter`` and ``reverter`` to ONNX bytes or files."""
    from ..models.agent import FeatureBatch
    from ..world.loader import collate_scenes

    adapter, reverter = new_session(models["adapter"]), new_session(models["reverter"])
    acc_p, acc_a = protocol.metric(), agent.metric()
    for scene in scenes:
        batch = collate_scenes([scene])
        sub = FeatureBatch.of_agents(batch, [0])
        f_local = agent.encode(batch)[0:1].numpy()
        f_proto = protocol.encode(batch)[0:1].numpy()
        adapted = torch.from_numpy(adapter.run(None, {"local_bev": f_local})[0])
        reverted = torch.from_numpy(reverter.run(None, {"protocol_bev": f_proto})[0])
        protocol.update_metric(acc_p, protocol.predict(protocol.decode(protocol.fuse(adapted, sub))), sub)
        agent.update_metric(acc_a, agent.predict(agent.decode(agent.fuse(reverted, sub))), sub)
    return {"scenes": len(scenes),
            "protocol_metric_on_adapted": {protocol.main_metric: float(acc_p.compute()[protocol.main_metric])},
            "local_metric_on_reverted": {agent.main_metric: float(acc_a.compute()[agent.main_metric])}}
