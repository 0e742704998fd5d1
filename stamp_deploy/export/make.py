"""Making a pack (the first of export's three steps; :mod:`.check` judges, :mod:`.write` writes).

A finished ``stamp fit-adapter`` folder is loaded (:func:`load_fitted_pair`); from
scenes handed in, golden samples are recorded and the adapter and reverter
exported to ONNX (:func:`make_pack`), the reverter also composed with the warp
into the receiver's frame (``reverter_warp``); reduced-precision twins are added
by :func:`make_twin`. Nothing here fetches scenes or writes files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import onnx
import torch

from ..atomic import sha256_bytes
from ..cfa.job import load_pair, load_protocol
from ..cfa.record import FIT_JSON, read_fit
from ..cfa.translator import AdapterReverterPair
from ..geometry.pose import bev_affine_theta, relative_transform
from ..geometry.warp import warp_features
from ..pack.integrity import graph_io
from ..pack.io import PAIR
from ..world.loader import collate_scenes
from ..zoo.registry import ModelCard
from ..zoo.resolve import resolve_agent
from .onnx_graph import OPSET, count_parameters, export_module, fp16_weights, with_warp
from .optimize import optimize_graph
from .quantize import INT8_RECIPE, count_stored_values, quantize_int8

__all__ = [
    "FittedPair",
    "PackModels",
    "load_fitted_pair",
    "golden_samples",
    "golden_outputs",
    "golden_thetas",
    "make_pack",
    "export_pair",
    "make_twin",
    "FP16_RECIPE",
]

FP16_RECIPE = {"mode": "fp16 weights cast to fp32 at load; inputs, outputs and compute fp32"}
# the manifest's num_parameters of a model: the float weights it stores, or for int8 twins the quantized ones
_STORED: dict[str | None, Callable[[onnx.ModelProto], int]] = {
    None: count_parameters,
    "fp16": count_parameters,
    "int8": count_stored_values,
}


@dataclass
class FittedPair:
    """A finished fit folder with the agent and protocol it was fitted for, all in eval mode."""

    fit_dir: Path
    fit: dict  # fit.json
    card: ModelCard  # the protocol's
    agent: torch.nn.Module
    protocol: torch.nn.Module
    pair: AdapterReverterPair


@dataclass
class PackModels:
    """What making gives: golden samples, and per model key its ONNX graph, bytes and manifest entry.

    ``records``: the manifest's ``fp16`` / ``int8`` blocks, how each twin was
    made; checking (:func:`.check.check_twin`) adds their ``task_metric``."""

    golden: dict[str, np.ndarray]
    golden_split: str
    specs: dict[str, tuple]  # role -> (input FeatureSpec, output FeatureSpec)
    graphs: dict[str, onnx.ModelProto] = field(default_factory=dict)
    exported: dict[str, onnx.ModelProto] = field(
        default_factory=dict
    )  # role -> the network as exported, before the rewrites
    blobs: dict[str, bytes] = field(default_factory=dict)
    entries: dict[str, dict] = field(default_factory=dict)
    records: dict[str, dict] = field(default_factory=dict)
    guard: dict | None = None  # the guard's profile (export.guard_profile), recorded in the manifest

    def add(self, role: str, twin: str | None, graph: onnx.ModelProto) -> None:
        key, blob = PAIR.key(role, twin), graph.SerializeToString()
        tensor = lambda vi: dict(zip(("name", "dtype", "shape"), graph_io(vi)))  # noqa: E731
        in_spec, out_spec = self.specs[role]
        self.graphs[key], self.blobs[key] = graph, blob
        self.entries[key] = {
            "file": PAIR.file(role, twin),
            "sha256": sha256_bytes(blob),
            "size_bytes": len(blob),
            "opset": OPSET,
            "precision": PAIR.precision(twin),
            "inputs": [tensor(vi) for vi in graph.graph.input],
            "output": tensor(graph.graph.output[0]),
            "input_spec": in_spec.to_dict(),
            "output_spec": out_spec.to_dict(),
            "num_parameters": _STORED[twin](graph),
        }

    def pair(self, twin: str | None = None) -> dict[str, bytes]:
        """``{"adapter": bytes, "reverter": bytes}`` of the fp32 models or of their ``twin``."""
        return {role: self.blobs[PAIR.key(role, twin)] for role in PAIR.networks}

    def compose(self, twin: str | None = None) -> None:
        """Add the models composed from another of the same precision (``reverter_warp``)."""
        for m in PAIR.models:
            if m.composes is not None:
                self.add(m.role, twin, with_warp(self.graphs[PAIR.key(m.composes, twin)], m.inputs[1].name))


def load_fitted_pair(fit_dir: str | Path, zoo=None) -> FittedPair:
    """The pair in ``fit_dir`` with the zoo's agent and protocol it was fitted for (refused if their weights changed)."""
    fit_dir = Path(fit_dir)
    fit_json = fit_dir / FIT_JSON
    if not fit_json.exists():
        raise FileNotFoundError(f"{fit_json}: no fit.json (not a finished `stamp fit-adapter` folder)")
    fit = read_fit(fit_json).to_dict()
    card, protocol = load_protocol(fit["protocol"]["name"], zoo)
    agent = resolve_agent(fit["agent"]["ref"], zoo)
    pair, fit = load_pair(fit_dir, agent, card)
    for m in (agent, protocol, pair):
        m.eval()
    return FittedPair(fit_dir, fit, card, agent, protocol, pair)


def golden_thetas(n: int, spec) -> np.ndarray:
    """``n`` warps into a receiver's frame for the golden samples of ``reverter_warp``: sample i is sent from
    (3 + 4i) m ahead and 2 m aside of the receiver, turned by 7 + 11i degrees (every warp moves cells off the grid)."""
    ego = np.zeros(6)
    poses = [np.array([3.0 + 4.0 * i, 2.0, 0.0, 0.0, 7.0 + 11.0 * i, 0.0]) for i in range(n)]
    return np.stack([bev_affine_theta(relative_transform(p, ego), spec, spec) for p in poses]).astype(np.float32)


@torch.no_grad()
def golden_samples(loaded: FittedPair, scenes: Sequence) -> dict[str, np.ndarray]:
    """Each scene's first agent: the adapter's input (the agent's BEV) and output, the reverter's (the protocol's BEV),
    and the reverter's output warped by :func:`golden_thetas` (``reverter_warp``'s)."""
    local, proto = [], []
    for scene in scenes:
        batch = collate_scenes([scene])
        local.append(loaded.agent.encode(batch)[0:1])
        proto.append(loaded.protocol.encode(batch)[0:1])
    return golden_outputs(loaded.pair, torch.cat(local), torch.cat(proto))


@torch.no_grad()
def golden_outputs(pair: AdapterReverterPair, x_local: torch.Tensor, x_protocol: torch.Tensor) -> dict[str, np.ndarray]:
    """The golden samples of ``pair`` for inputs ``x_local`` (adapter) and ``x_protocol`` (reverter, reverter_warp)."""
    spec = pair.local
    reverted, theta = pair.reverter(x_protocol), golden_thetas(len(x_protocol), spec)
    return {
        "adapter.input": x_local.numpy(),
        "adapter.output": pair.adapter(x_local).numpy(),
        "reverter.input": x_protocol.numpy(),
        "reverter.output": reverted.numpy(),
        "reverter_warp.input": x_protocol.numpy(),
        "reverter_warp.theta": theta,
        "reverter_warp.output": warp_features(reverted, theta, (spec.height, spec.width)).numpy(),
    }


def make_pack(
    loaded: FittedPair, golden_scenes: Sequence, stage: Callable[[str], None] | None = None, golden_split: str = "test"
) -> PackModels:
    """Golden samples from ``golden_scenes`` (of ``golden_split``) and the fp32 ONNX adapter, reverter and reverter_warp."""
    (stage or (lambda msg: None))("exporting adapter and reverter to ONNX")
    return export_pair(loaded.pair, golden_samples(loaded, golden_scenes), golden_split)


def export_pair(pair: AdapterReverterPair, golden: dict[str, np.ndarray], golden_split: str) -> PackModels:
    """The fp32 models of ``pair``: the networks exported from torch on the golden inputs and rewritten for onnxruntime
    (:mod:`.optimize`, exact), then the models composed from them."""
    made = PackModels(
        golden,
        golden_split,
        {
            "adapter": (pair.local, pair.protocol),
            "reverter": (pair.protocol, pair.local),
            "reverter_warp": (pair.protocol, pair.local),
        },
    )
    for role, module in (("adapter", pair.adapter), ("reverter", pair.reverter)):
        io = PAIR.model(role)
        axis = io.input.dynamic_axes[0]
        example = torch.from_numpy(golden[f"{role}.input"])
        made.exported[role] = export_module(
            module, example, io.input.name, io.output.name, axis=axis.name, max_axis=axis.max
        )
        made.add(role, None, optimize_graph(made.exported[role]))
    made.compose()
    return made


def make_twin(
    made: PackModels,
    twin: str,
    calibration: dict[str, list[np.ndarray]] | None = None,
    calibration_split: str = "train",
) -> None:
    """Add the ``twin`` (``"fp16"`` or ``"int8"``) of the adapter and reverter to ``made``.

    fp16: the same graphs with fp16 weights. int8: QDQ graphs calibrated on
    ``calibration`` (``{role: [features]}`` from :func:`.quantize.calibration_features`
    over scenes of ``calibration_split``), which only int8 twins take; they quantize the networks as exported
    (onnxruntime's quantizer does not read the rewritten graphs' ``Resize`` with ``axes``)."""
    PAIR.twin(twin)  # a KeyError naming the known twins
    if twin == "int8" and calibration is None:
        raise ValueError("int8 twins need calibration features (quantize.calibration_features)")
    if twin != "int8" and calibration is not None:
        raise ValueError(f"{twin} twins take no calibration features")
    for role in PAIR.networks:
        made.add(
            role,
            twin,
            fp16_weights(made.graphs[PAIR.key(role)])
            if calibration is None
            else quantize_int8(made.exported[role], calibration[role]),
        )
    made.compose(twin)
    if calibration is None:
        made.records[twin] = dict(FP16_RECIPE)
    else:
        made.records[twin] = {
            **INT8_RECIPE,
            "calibration_data": {"split": calibration_split, "scenes": len(calibration["adapter"])},
        }
