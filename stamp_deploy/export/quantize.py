"""int8 twins of a pack's adapter and reverter: onnxruntime static quantization, calibrated on real features.

``onnxruntime.quantization.quantize_static`` in the QDQ format (QuantizeLinear /
DequantizeLinear pairs around each quantized operator, all in the default ONNX
domain, so the integrity checks of :mod:`stamp_deploy.pack.integrity` hold
unchanged) with per-channel int8 weights. Activations are uint8 (U8S8): the
combination onnxruntime's x86 kernels run on VNNI (``vpdpbusd`` multiplies
unsigned by signed bytes); int8 activations (S8S8) measured slower than fp32
here. Activation ranges come from a calibration pass over real encoder features
of the *training* split: the agent's local BEV for the adapter, the protocol
model's BEV for the reverter. ``quant_pre_process`` (shape inference and
onnxruntime's basic graph optimisations) runs first, as onnxruntime recommends.

Inputs and outputs stay float32 (the manifest's contract does not change);
the twin is judged by the downstream task metric, not elementwise.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Iterable

import numpy as np
import onnx
from onnx import numpy_helper

from ..pack.integrity import DEFAULT_DOMAINS
from ..pack.io import INT8_TASK_TOLERANCE, PAIR

__all__ = [
    "INT8_TASK_TOLERANCE",
    "INT8_RECIPE",
    "calibration_features",
    "quantize_int8",
    "count_stored_values",
    "int8_bench",
]

# Weights use 7 of their 8 bits (onnxruntime's reduce_range): its U8S8 kernels on x86 CPUs without VNNI sum pairs of
# uint8 x int8 products in int16 (VPMADDUBSW), which saturates with full-range weights, so the same twin was less
# accurate there than on a VNNI CPU; with 7-bit weights no pair can saturate, on any x86 CPU.
INT8_RECIPE = {
    "format": "QDQ",
    "weights": "int8 with 7-bit range (reduce_range), per output channel",
    "activations": "uint8, per tensor",
    "calibration": "MinMax over real features of the training split",
    "preprocess": "quant_pre_process",
}


def calibration_features(agent, protocol, scenes: Iterable) -> dict[str, list[np.ndarray]]:
    """``{"adapter": [agent BEV (1, C, H, W)], "reverter": [protocol BEV]}`` of each scene's first agent."""
    import torch

    from ..world.loader import collate_scenes

    out: dict[str, list[np.ndarray]] = {"adapter": [], "reverter": []}
    with torch.no_grad():
        for scene in scenes:
            batch = collate_scenes([scene])
            out["adapter"].append(agent.encode(batch)[0:1].numpy())
            out["reverter"].append(protocol.encode(batch)[0:1].numpy())
    return out


class _Reader:
    """onnxruntime's CalibrationDataReader protocol over a list of arrays."""

    def __init__(self, name: str, samples: list[np.ndarray]):
        self._items = iter([{name: np.ascontiguousarray(x, np.float32)} for x in samples])

    def get_next(self):
        return next(self._items, None)

    def rewind(self):  # pragma: no cover - called by some calibrators
        pass


def _clean(model: onnx.ModelProto) -> onnx.ModelProto:
    """Drop what the quantizer leaves behind that a pack does not need: unused opset imports
    (quant_pre_process declares every domain onnxruntime knows), value_info, names and notes."""
    used = {n.domain for n in model.graph.node}
    keep = [o for o in model.opset_import if o.domain in DEFAULT_DOMAINS or o.domain in used]
    del model.opset_import[:]
    model.opset_import.extend(keep)
    del model.metadata_props[:]
    model.doc_string = ""
    model.producer_name, model.producer_version = "stamp", ""
    g = model.graph
    del g.value_info[:]
    for n in g.node:
        n.name, n.doc_string = "", ""
    return model


def _quantize_folder(folder: Path) -> None:
    """``folder/model.onnx`` calibrated on ``folder/calibration.npy`` -> ``folder/int8.onnx``.

    Runs in a process of its own (``python -m stamp_deploy.export.quantize FOLDER``): onnxruntime's
    preprocessing and calibrator create sessions with their own threads, which a process that already
    has stamp's global onnxruntime thread pool (an engine was made) refuses to load."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static

    src, pre, out = folder / "model.onnx", folder / "pre.onnx", folder / "int8.onnx"
    x = np.load(folder / "calibration.npy")
    name = onnx.load(str(src), load_external_data=False).graph.input[0].name
    quant_pre_process(str(src), str(pre))
    quantize_static(
        str(pre),
        str(out),
        _Reader(name, [x[i : i + 1] for i in range(len(x))]),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        reduce_range=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        calibrate_method=CalibrationMethod.MinMax,
    )


def quantize_int8(model: onnx.ModelProto, samples: list[np.ndarray]) -> onnx.ModelProto:
    """The int8 QDQ twin of ``model`` (one float input), calibrated on ``samples`` (in a child process)."""
    if not samples:
        raise ValueError("int8 quantization needs at least one calibration sample")
    opset = next(o.version for o in model.opset_import if o.domain in DEFAULT_DOMAINS)
    with tempfile.TemporaryDirectory(prefix="stamp-int8-") as d:
        onnx.save(model, str(Path(d) / "model.onnx"))
        np.save(Path(d) / "calibration.npy", np.concatenate([np.asarray(x, np.float32) for x in samples]))
        r = subprocess.run([sys.executable, "-m", "stamp_deploy.export.quantize", d], capture_output=True, text=True)
        if r.returncode != 0 or not (Path(d) / "int8.onnx").is_file():
            raise RuntimeError(f"int8 quantization failed (exit {r.returncode}): {(r.stderr or r.stdout)[-2000:]}")
        q = onnx.load(str(Path(d) / "int8.onnx"))
    q = _clean(q)
    foreign = sorted({n.domain for n in q.graph.node} - set(DEFAULT_DOMAINS))
    if foreign:
        raise ValueError(
            f"int8 quantization produced operators outside the default ONNX domain ({foreign}); packs refuse them"
        )
    got = next((o.version for o in q.opset_import if o.domain in DEFAULT_DOMAINS), None)
    if got != opset:
        raise ValueError(f"int8 quantization changed the opset from {opset} to {got}")
    onnx.checker.check_model(q, full_check=True)
    return q


def count_stored_values(model: onnx.ModelProto) -> int:
    """Weight values stored in a QDQ graph: the quantized tensors a DequantizeLinear reads (int8 weights,
    int32 biases) and float initializers used otherwise (not scales or zero points)."""
    init = {t.name: t for t in model.graph.initializer}
    quantized, qparams = set(), set()
    for n in model.graph.node:
        if n.op_type in ("DequantizeLinear", "QuantizeLinear"):
            if n.op_type == "DequantizeLinear" and n.input[0] in init:
                quantized.add(n.input[0])
            qparams.update(n.input[1:])
    total = 0
    for t in model.graph.initializer:
        if t.name in quantized or (
            t.name not in qparams and t.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16)
        ):
            total += int(numpy_helper.to_array(t).size)
    return total


def _timed(fp32: bytes, int8: bytes, x: np.ndarray, name: str, runs: int) -> dict:
    """Bytes and median onnxruntime latency of an fp32 graph and its int8 twin on input ``x``."""
    from ..runtime.sessions import new_session
    from .bench import _median_ms

    s32, s8 = new_session(fp32), new_session(int8)
    ms32 = _median_ms(lambda: s32.run(None, {name: x}), runs)
    ms8 = _median_ms(lambda: s8.run(None, {name: x}), runs)
    return {
        "fp32_bytes": len(fp32),
        "int8_bytes": len(int8),
        "int8_over_fp32_bytes": round(len(int8) / len(fp32), 3),
        "fp32_ms": round(ms32, 2),
        "int8_ms": round(ms8, 2),
        "int8_speedup": round(ms32 / ms8, 2),
    }


def _paper_shapes_int8(runs: int, calib: int) -> dict:
    """A fresh pair at the paper's shapes, its int8 twins calibrated on random inputs (timing only)."""
    import torch

    from ..cfa.translator import AdapterReverterPair
    from .bench import PAPER_LOCAL, PAPER_PROTOCOL
    from .onnx_graph import export_module

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    out = {}
    pair = AdapterReverterPair(PAPER_LOCAL, PAPER_PROTOCOL).eval()
    for role, module, spec in (("adapter", pair.adapter, PAPER_LOCAL), ("reverter", pair.reverter, PAPER_PROTOCOL)):
        shape = (1, spec.channels, spec.height, spec.width)
        g = export_module(module, torch.randn(*shape), "in", "out")
        samples = [rng.standard_normal(shape, dtype=np.float32) for _ in range(calib)]
        q = quantize_int8(g, samples)
        out[role] = {
            "input": list(shape),
            **_timed(g.SerializeToString(), q.SerializeToString(), samples[0], "in", runs),
        }
    return out


def _pack_int8(pack_dir: Path, m, runs: int) -> dict:
    """A pack's fp32 models and int8 twins on its golden input, with the task metrics recorded at export."""
    from safetensors.numpy import load_file

    golden = load_file(str(pack_dir / m.golden.file))
    out = {
        "pack": str(pack_dir),
        "models": {},
        "task_metric": m.int8["task_metric"],
        "calibration": m.int8["calibration_data"],
    }
    for role in PAIR.networks:
        e32, e8 = m.models[role], m.models[f"{role}.int8"]
        x = golden[f"{role}.input"][0:1]
        out["models"][role] = {
            "input": list(x.shape),
            **_timed((pack_dir / e32.file).read_bytes(), (pack_dir / e8.file).read_bytes(), x, e32.input.name, runs),
        }
    return out


def int8_bench(pack_dir=None, threads: int = 2, runs: int = 20, calib: int = 4) -> dict:
    """int8 against fp32 in the same run: ONNX bytes and onnxruntime latency of adapter and reverter at the
    paper's shapes (a fresh pair, calibrated on random inputs: timing only) and, with a pack holding int8
    twins, of that pack's models on its golden input, with the task metrics recorded at export."""
    from ..pack.manifest import load_manifest
    from ..runtime.sessions import use_global_pool

    m = None
    if pack_dir is not None:  # refuse a pack without int8 twins before timing anything
        pack_dir = Path(pack_dir)
        m = load_manifest(pack_dir)
        if "adapter.int8" not in m.models:
            raise ValueError(f"{pack_dir}: no int8 twins (export the pack with --int8)")
    use_global_pool(threads)
    out: dict = {"threads": threads, "runs": runs, "vnni": _has_vnni(), "paper_shapes": _paper_shapes_int8(runs, calib)}
    if m is not None:
        out["pack"] = _pack_int8(pack_dir, m, runs)
    return out


def _has_vnni() -> bool | None:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    return "avx512_vnni" in flags or "avx_vnni" in flags


if __name__ == "__main__":  # the child process of quantize_int8
    _quantize_folder(Path(sys.argv[1]))
