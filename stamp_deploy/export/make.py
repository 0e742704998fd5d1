"""Making a pack (the first of export's three steps; :mod:`.check` judges, :mod:`.write` writes).

A finished ``stamp fit-adapter`` folder is loaded (:func:`load_fitted_pair`); from
scenes handed in, golden samples are recorded and the adapter and reverter
exported to ONNX (:func:`make_pack`); reduced-precision twins are added by
:func:`make_twin`. Nothing here fetches scenes or writes files.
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
from ..pack.integrity import graph_io
from ..pack.io import PAIR
from ..world.loader import collate_scenes
from ..zoo.registry import ModelCard
from ..zoo.resolve import resolve_agent
from .onnx_graph import OPSET, count_parameters, export_module, fp16_weights
from .quantize import INT8_RECIPE, count_stored_values, quantize_int8

__all__ = ["FittedPair", "PackModels", "load_fitted_pair", "golden_samples", "make_pack", "make_twin", "FP16_RECIPE"]

FP16_RECIPE = {"mode": "fp16 weights cast to fp32 at load; inputs, outputs and compute fp32"}
# the manifest's num_parameters of a model: the float weights it stores, or for int8 twins the quantized ones
_STORED: dict[str | None, Callable[[onnx.ModelProto], int]] = {None: count_parameters, "fp16": count_parameters,
                                                                 "int8": count_stored_values}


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
    blobs: dict[str, bytes] = field(default_factory=dict)
    entries: dict[str, dict] = field(default_factory=dict)
    records: dict[str, dict] = field(default_factory=dict)

    def add(self, role: str, twin: str | None, graph: onnx.ModelProto) -> None:
        key, blob = PAIR.key(role, twin), graph.SerializeToString()
        (iname, idtype, ishape), (oname, odtype, oshape) = graph_io(graph.graph.input[0]), graph_io(graph.graph.output[0])
        in_spec, out_spec = self.specs[role]
        self.graphs[key], self.blobs[key] = graph, blob
        self.entries[key] = {
            "file": PAIR.file(role, twin), "sha256": sha256_bytes(blob), "size_bytes": len(blob), "opset": OPSET,
            "precision": PAIR.precision(twin),
            "input": {"name": iname, "dtype": idtype, "shape": ishape},
            "output": {"name": oname, "dtype": odtype, "shape": oshape},
            "input_spec": in_spec.to_dict(), "output_spec": out_spec.to_dict(),
            "num_parameters": _STORED[twin](graph),
        }

    def pair(self, twin: str | None = None) -> dict[str, bytes]:
        """``{"adapter": bytes, "reverter": bytes}`` of the fp32 models or of their ``twin``."""
        return {role: self.blobs[PAIR.key(role, twin)] for role in PAIR.roles}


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


@torch.no_grad()
def golden_samples(loaded: FittedPair, scenes: Sequence) -> dict[str, np.ndarray]:
    """Each scene's first agent: the adapter's input (the agent's BEV) and output, the reverter's (the protocol's BEV)."""
    local, proto = [], []
    for scene in scenes:
        batch = collate_scenes([scene])
        local.append(loaded.agent.encode(batch)[0:1])
        proto.append(loaded.protocol.encode(batch)[0:1])
    x_l, x_p = torch.cat(local), torch.cat(proto)
    return {"adapter.input": x_l.numpy(), "adapter.output": loaded.pair.adapter(x_l).numpy(),
            "reverter.input": x_p.numpy(), "reverter.output": loaded.pair.reverter(x_p).numpy()}


def make_pack(loaded: FittedPair, golden_scenes: Sequence, stage: Callable[[str], None] | None = None,
              golden_split: str = "test") -> PackModels:
    """Golden samples from ``golden_scenes`` (of ``golden_split``) and the fp32 ONNX adapter and reverter."""
    pair = loaded.pair
    made = PackModels(golden_samples(loaded, golden_scenes), golden_split,
                      {"adapter": (pair.local, pair.protocol), "reverter": (pair.protocol, pair.local)})
    (stage or (lambda msg: None))("exporting adapter and reverter to ONNX")
    for role, module in (("adapter", pair.adapter), ("reverter", pair.reverter)):
        io = PAIR.model(role)
        axis = io.input.dynamic_axes[0]
        example = torch.from_numpy(made.golden[f"{role}.input"])
        made.add(role, None, export_module(module, example, io.input.name, io.output.name, axis=axis.name, max_axis=axis.max))
    return made


def make_twin(made: PackModels, twin: str, calibration: dict[str, list[np.ndarray]] | None = None,
              calibration_split: str = "train") -> None:
    """Add the ``twin`` (``"fp16"`` or ``"int8"``) of the adapter and reverter to ``made``.

    fp16: the same graphs with fp16 weights. int8: QDQ graphs calibrated on
    ``calibration`` (``{role: [features]}`` from :func:`.quantize.calibration_features`
    over scenes of ``calibration_split``), which only int8 twins take."""
    PAIR.twin(twin)  # a KeyError naming the known twins
    if twin == "int8" and calibration is None:
        raise ValueError("int8 twins need calibration features (quantize.calibration_features)")
    if twin != "int8" and calibration is not None:
        raise ValueError(f"{twin} twins take no calibration features")
    for role in PAIR.roles:
        fp32 = made.graphs[PAIR.key(role)]
        made.add(role, twin, fp16_weights(fp32) if calibration is None else quantize_int8(fp32, calibration[role]))
    if calibration is None:
        made.records[twin] = dict(FP16_RECIPE)
    else:
        made.records[twin] = {**INT8_RECIPE, "calibration_data": {"split": calibration_split, "scenes": len(calibration["adapter"])}}
