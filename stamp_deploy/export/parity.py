"""Torch/ONNX parity of a pack: the numbers ``stamp verify`` reports.

* golden samples: the ONNX models replay the recorded torch outputs
  (``reverter_warp``: the torch reverter followed by ``F.grid_sample``, within
  :data:`~stamp_deploy.pack.io.WARP_RTOL` of the largest magnitude, fp32);
* rebuilt torch modules (from the pack's source weights) against onnxruntime
  on the golden inputs and on seeded random inputs at batch 1 and 2;
* the fp16 twins against the fp32 torch modules, within :data:`FP16_RTOL`;
* the downstream task metric of the fp16 twins against the fp32 pack;
* int8 twins: the elementwise differences are reported but not judged (an
  int8 activation is off by up to half a quantization step by design); they
  are judged by the downstream task metric, within
  :data:`~stamp_deploy.export.quantize.INT8_TASK_TOLERANCE` (0.01) of the fp32
  pack on test scenes (:func:`int8_task_report`).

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
from ..geometry.pose import bev_affine_theta, relative_transform
from ..geometry.warp import warp_features
from ..models.train import load_weights
from ..pack.io import FP16_RTOL, FP32_ATOL, LOCAL_BEV, PROTOCOL_BEV, TASK_TOLERANCE, WARP_RTOL
from ..pack.manifest import Manifest
from ..runtime.golden import golden_feeds
from ..runtime.sessions import new_session

__all__ = [
    "FP32_ATOL",
    "FP16_RTOL",
    "TASK_TOLERANCE",
    "difference",
    "parity_report",
    "task_metrics",
    "task_comparison",
    "int8_task_report",
]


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


def _holds(diff: dict, precision: str, warped: bool) -> bool | None:
    """Elementwise verdict; None for int8 twins (judged by the task metric instead)."""
    if precision == "int8-qdq":
        return None
    if precision == "fp32":
        return diff["max_rel"] <= WARP_RTOL if warped else diff["max_abs"] <= FP32_ATOL
    return diff["max_rel"] <= FP16_RTOL


def _tolerance(precision: str, warped: bool) -> str:
    if precision == "int8-qdq":
        return "reported only: judged by the task metric"
    if precision == "fp32":
        return f"max_rel <= {WARP_RTOL}" if warped else f"max_abs <= {FP32_ATOL}"
    return f"max_rel <= {FP16_RTOL}"


def _torch_model(pair: AdapterReverterPair, role: str):
    """The torch reference of a pack role: ``fn(inputs as numpy arrays) -> numpy array``."""
    if role == "reverter_warp":
        spec = pair.local
        return lambda x, theta: warp_features(
            pair.reverter(torch.from_numpy(x)), theta, (spec.height, spec.width)
        ).numpy()
    module = pair.adapter if role == "adapter" else pair.reverter
    return lambda x: module(torch.from_numpy(x)).numpy()


def _random_inputs(entry, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Seeded random inputs of a model at ``batch``: N(0, 1) features; for ``theta``, random rigid warps."""
    x = rng.standard_normal((batch, *entry.input.shape[1:]), dtype=np.float32)
    if len(entry.inputs) == 1:
        return [x]
    spec = entry.output_spec
    poses = [np.array([*rng.uniform(-20, 20, 2), 0.0, 0.0, rng.uniform(-180, 180), 0.0]) for _ in range(batch)]
    theta = np.stack([bev_affine_theta(relative_transform(p, np.zeros(6)), spec, spec) for p in poses]).astype(
        np.float32
    )
    return [x, theta]


def _model_checks(sess, entry, reference, golden: dict, role: str, batches, rng) -> dict:
    """A model's differences: golden samples (recorded and rebuilt torch) and seeded random inputs."""
    names = [t.name for t in entry.inputs]
    run = lambda xs: sess.run(None, dict(zip(names, xs)))[0]  # noqa: E731
    xs = list(golden_feeds(golden, role, names).values())
    out = run(xs)
    checks = {
        "golden (recorded torch output)": difference(golden[f"{role}.output"], out),
        "golden (rebuilt torch)": difference(reference(*xs), out),
    }
    for b in batches:
        r = _random_inputs(entry, b, rng)
        checks[f"random batch {b}"] = difference(reference(*r), run(r))
    return checks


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
        warped = len(entry.inputs) > 1
        batches = random_batches if entry.input.shape[0] == -1 else (entry.input.shape[0],)
        checks = _model_checks(
            new_session(pack_dir / entry.file), entry, _torch_model(pair, role), golden, role, batches, rng
        )
        for d in checks.values():
            d["ok"] = _holds(d, entry.precision, warped)
            report["ok"] &= d["ok"] is not False
        report["models"][key] = {
            "precision": entry.precision,
            "tolerance": _tolerance(entry.precision, warped),
            "checks": checks,
        }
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
        adapted = torch.from_numpy(adapter.run(None, {LOCAL_BEV: f_local})[0])
        reverted = torch.from_numpy(reverter.run(None, {PROTOCOL_BEV: f_proto})[0])
        protocol.update_metric(acc_p, protocol.predict(protocol.decode(protocol.fuse(adapted, sub))), sub)
        agent.update_metric(acc_a, agent.predict(agent.decode(agent.fuse(reverted, sub))), sub)
    return {
        "scenes": len(scenes),
        "protocol_metric_on_adapted": {protocol.main_metric: float(acc_p.compute()[protocol.main_metric])},
        "local_metric_on_reverted": {agent.main_metric: float(acc_a.compute()[agent.main_metric])},
    }


def task_comparison(
    reference: dict, twin: dict, agent, protocol, scenes, tolerance: float, label: str, ref_metrics: dict | None = None
) -> dict:
    """Task metrics of a twin pair of models against the reference pair on ``scenes``:
    ``{split, scenes, fp32, LABEL, abs_difference, tolerance, ok}``."""
    m_ref = ref_metrics or task_metrics(reference, agent, protocol, scenes)
    m_twin = task_metrics(twin, agent, protocol, scenes)
    deltas = {
        f"{side}/{k}": abs(m_twin[side][k] - m_ref[side][k])
        for side in ("protocol_metric_on_adapted", "local_metric_on_reverted")
        for k in m_ref[side]
    }
    return {
        "split": "test",
        "scenes": len(scenes),
        "fp32": m_ref,
        label: m_twin,
        "abs_difference": deltas,
        "tolerance": tolerance,
        "ok": max(deltas.values()) <= tolerance,
    }


def int8_task_report(
    pack_dir: str | Path, manifest: Manifest, scenes: int = 20, root=None, seed: int = 0, zoo=None
) -> dict:
    """The int8 twins' task metrics against the fp32 models of the same (intact) pack, measured now on
    ``scenes`` test scenes with the zoo's agent and protocol (refused if they are not the pack's weights)."""
    from ..cfa.cache import model_digest
    from ..cfa.job import load_protocol
    from ..pack.io import INT8_TASK_TOLERANCE
    from ..pack.manifest import PackError
    from ..world.dataset import first_scenes
    from ..zoo.resolve import resolve_agent

    pack_dir = Path(pack_dir)
    if "adapter.int8" not in manifest.models:
        raise PackError(f"{pack_dir}: no int8 twins (export with --int8)")
    card, protocol = load_protocol(manifest.protocol.name, zoo)
    if card.protocol["weights_sha256"] != manifest.protocol.weights_sha256:
        raise PackError(
            f"{pack_dir}: exported for other weights of protocol {manifest.protocol.name}; cannot measure its task metric"
        )
    agent = resolve_agent(manifest.agent.ref, zoo)
    if model_digest(agent) != manifest.agent.model_sha256:
        raise PackError(
            f"{pack_dir}: exported for other weights of agent {manifest.agent.ref}; cannot measure its task metric"
        )
    agent.eval(), protocol.eval()
    test = first_scenes("test", scenes, root, seed)
    files = {k: pack_dir / manifest.models[k].file for k in ("adapter", "reverter", "adapter.int8", "reverter.int8")}
    return task_comparison(
        {"adapter": files["adapter"], "reverter": files["reverter"]},
        {"adapter": files["adapter.int8"], "reverter": files["reverter.int8"]},
        agent,
        protocol,
        test,
        INT8_TASK_TOLERANCE,
        "int8",
    )
