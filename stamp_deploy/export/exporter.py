"""``stamp export``: a fitted pair -> a pack (see :mod:`stamp_deploy.pack.manifest`).

The pack is assembled in a temporary folder beside its destination and
renamed into place only when complete (and signed, if asked), so a failed or
interrupted export leaves no half pack behind and an existing pack is
replaced in one step.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import onnxruntime
import torch
from safetensors.numpy import save_file

from .. import __version__
from ..atomic import atomic_dir, sha256_bytes, sha256_file, write_bytes, write_text
from ..cfa.job import fit_dir_name, load_pair, load_protocol
from ..models.resolve import resolve_agent
from ..pack.integrity import graph_io
from ..pack.manifest import MANIFEST, PACK_NAME, Manifest, PackError
from ..pack.triton import triton_files
from ..world.dataset import SceneShards, default_dataset, generate_split
from ..world.loader import collate_scenes
from ..world.simulate import WorldConfig
from .onnx_graph import OPSET, count_parameters, export_module, fp16_weights
from .parity import TASK_TOLERANCE, task_comparison
from .quantize import INT8_RECIPE, INT8_TASK_TOLERANCE, calibration_features, count_stored_values, quantize_int8

__all__ = ["export_pack", "default_pack_name", "PACKS_ROOT"]

PACKS_ROOT = Path("exports") / "packs"

GOLDEN_FILE = "golden.safetensors"
SOURCE_FILE = "source/pair.safetensors"


def default_pack_name(agent_ref: str, group: str) -> str:
    return f"{group}--{fit_dir_name(agent_ref)}"


def _entry(model: onnx.ModelProto, file: str, data: bytes, precision: str, in_spec, out_spec,
           num_parameters: Callable[[onnx.ModelProto], int] = count_parameters) -> dict:
    (iname, idtype, ishape), (oname, odtype, oshape) = graph_io(model.graph.input[0]), graph_io(model.graph.output[0])
    return {
        "file": file, "sha256": sha256_bytes(data), "size_bytes": len(data), "opset": OPSET, "precision": precision,
        "input": {"name": iname, "dtype": idtype, "shape": ishape},
        "output": {"name": oname, "dtype": odtype, "shape": oshape},
        "input_spec": in_spec.to_dict(), "output_spec": out_spec.to_dict(),
        "num_parameters": num_parameters(model),
    }


@torch.no_grad()
def _golden(agent, protocol, pair, scenes) -> dict[str, np.ndarray]:
    local, proto = [], []
    for scene in scenes:
        batch = collate_scenes([scene])
        local.append(agent.encode(batch)[0:1])
        proto.append(protocol.encode(batch)[0:1])
    x_l, x_p = torch.cat(local), torch.cat(proto)
    return {"adapter.input": x_l.numpy(), "adapter.output": pair.adapter(x_l).numpy(),
            "reverter.input": x_p.numpy(), "reverter.output": pair.reverter(x_p).numpy()}


def export_pack(
    fit_dir: str | Path,
    out_dir: str | Path | None = None,
    name: str | None = None,
    group: str | None = None,
    fp16: bool = False,
    int8: bool = False,
    calib_scenes: int = 32,
    triton: bool = False,
    sign_key: str | Path | None = None,
    golden_samples: int = 2,
    task_scenes: int = 50,
    root: str | Path | None = None,
    seed: int = 0,
    zoo=None,
    stage: Callable[[str], None] | None = None,
) -> Manifest:
    """Export the pair in ``fit_dir`` as a pack in ``out_dir`` (default ``exports/packs/NAME``); returns its manifest.

    ``group`` names the collaboration group the pack is for (default: the
    protocol's name). With ``fp16``, fp16-weight twins are added and their
    task metric on ``task_scenes`` test scenes must be within 0.005 of the
    fp32 pack's, or the export fails. With ``int8``, int8 QDQ twins are added
    (:mod:`.quantize`), calibrated on ``calib_scenes`` training scenes; their
    task metric must be within 0.01 of the fp32 pack's.
    """
    stage = stage or (lambda msg: None)
    fit_dir = Path(fit_dir)
    fit_json = fit_dir / "fit.json"
    if not fit_json.exists():
        raise FileNotFoundError(f"{fit_json}: no fit.json (not a finished `stamp fit-adapter` folder)")
    fit = json.loads(fit_json.read_text())
    card, protocol = load_protocol(fit["protocol"]["name"], zoo)
    agent = resolve_agent(fit["agent"]["ref"], zoo)
    pair, fit = load_pair(fit_dir, agent, card)
    group = group or card.name
    name = name or default_pack_name(fit["agent"]["ref"], group)
    if not PACK_NAME.match(name):
        raise PackError(f"pack name {name!r}: use letters, digits, '_', '.', '-' (at most 128)")
    out_dir = Path(out_dir) if out_dir is not None else PACKS_ROOT / name
    if sign_key is not None and not Path(sign_key).is_file():
        raise FileNotFoundError(f"{sign_key}: no such signing key (make one with `stamp keys generate`)")
    for m in (agent, protocol, pair):
        m.eval()

    stage("golden samples from the test split")
    data = default_dataset(root, seed)
    if int8 and calib_scenes < 1:
        raise ValueError(f"calib_scenes must be >= 1, got {calib_scenes}")
    n_test = max(golden_samples, task_scenes if fp16 or int8 else 0)
    generate_split(data, "test", n_test, WorldConfig(), seed=seed, workers=2)
    scenes = SceneShards(data, "test")[:n_test]
    golden = _golden(agent, protocol, pair, scenes[:golden_samples])

    stage("exporting adapter and reverter to ONNX")
    graphs = {
        "adapter": export_module(pair.adapter, torch.from_numpy(golden["adapter.input"]), "local_bev", "protocol_bev"),
        "reverter": export_module(pair.reverter, torch.from_numpy(golden["reverter.input"]), "protocol_bev", "local_bev"),
    }
    specs = {"adapter": (pair.local, pair.protocol), "reverter": (pair.protocol, pair.local)}
    blobs = {k: g.SerializeToString() for k, g in graphs.items()}
    entries = {k: _entry(graphs[k], f"{k}.onnx", blobs[k], "fp32", *specs[k]) for k in graphs}
    fp16_info, m32 = None, None
    if fp16:
        stage("fp16 twins and their task metric")
        for k in list(graphs):
            g16 = fp16_weights(graphs[k])
            blobs[f"{k}.fp16"] = g16.SerializeToString()
            entries[f"{k}.fp16"] = _entry(g16, f"{k}.fp16.onnx", blobs[f"{k}.fp16"], "fp16-weights", *specs[k])
        test = scenes[:task_scenes]
        cmp16 = task_comparison({"adapter": blobs["adapter"], "reverter": blobs["reverter"]},
                                {"adapter": blobs["adapter.fp16"], "reverter": blobs["reverter.fp16"]},
                                agent, protocol, test, TASK_TOLERANCE, "fp16")
        m32 = cmp16["fp32"]  # the fp32 task metrics, for the int8 comparison too
        fp16_info = {"mode": "fp16 weights cast to fp32 at load; inputs, outputs and compute fp32",
                     "task_metric": {k: v for k, v in cmp16.items() if k != "ok"}}
        deltas = cmp16["abs_difference"]
        worst = max(deltas.values())
        if worst > TASK_TOLERANCE:
            raise PackError(f"fp16 twins change the task metric by {worst:.4f} (> {TASK_TOLERANCE}) on {len(test)} test scenes: {deltas}")
    int8_info = None
    if int8:
        stage(f"int8 twins: calibrating on {calib_scenes} training scenes")
        generate_split(data, "train", calib_scenes, WorldConfig(), seed=seed, workers=2)
        calib = calibration_features(agent, protocol, SceneShards(data, "train")[:calib_scenes])
        for k in list(graphs):
            g8 = quantize_int8(graphs[k], calib[k])
            blobs[f"{k}.int8"] = g8.SerializeToString()
            entries[f"{k}.int8"] = _entry(g8, f"{k}.int8.onnx", blobs[f"{k}.int8"], "int8-qdq", *specs[k],
                                          num_parameters=count_stored_values)
        stage("int8 task metric against fp32")
        test = scenes[:task_scenes]
        cmp = task_comparison({"adapter": blobs["adapter"], "reverter": blobs["reverter"]},
                              {"adapter": blobs["adapter.int8"], "reverter": blobs["reverter.int8"]},
                              agent, protocol, test, INT8_TASK_TOLERANCE, "int8", ref_metrics=m32)
        int8_info = {**INT8_RECIPE, "calibration_data": {"split": "train", "scenes": calib_scenes},
                     "task_metric": {k: v for k, v in cmp.items() if k != "ok"}}
        if not cmp["ok"]:
            raise PackError(f"int8 twins change the task metric by {max(cmp['abs_difference'].values()):.4f} "
                            f"(> {INT8_TASK_TOLERANCE}) on {len(test)} test scenes: {cmp['abs_difference']}")

    with atomic_dir(out_dir) as tmp:  # the pack appears whole or not at all
        stage("writing the pack")
        files: dict[str, str] = {}
        for k, e in entries.items():
            write_bytes(tmp / e["file"], blobs[k])
            files[e["file"]] = e["sha256"]
        save_file({k: np.ascontiguousarray(v) for k, v in golden.items()}, str(tmp / GOLDEN_FILE))
        (tmp / "source").mkdir()
        shutil.copyfile(fit_dir / "pair.safetensors", tmp / SOURCE_FILE)
        for rel in (GOLDEN_FILE, SOURCE_FILE):
            os.chmod(tmp / rel, 0o644)
            files[rel] = sha256_file(tmp / rel)
        manifest_data = {
            "schema_version": 1,
            "name": name,
            "group": group,
            "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "protocol": {"name": card.name, "id": card.protocol["id"], "version": card.protocol["version"],
                         "weights_sha256": card.protocol["weights_sha256"], "feature_spec": protocol.feature_spec.to_dict()},
            "agent": {"ref": fit["agent"]["ref"], "model_sha256": fit["agent"]["sha256"], "feature_spec": agent.feature_spec.to_dict(),
                      "task": getattr(agent, "task", None), "main_metric": agent.main_metric},
            "models": entries,
            "files": files,
            "golden": {"file": GOLDEN_FILE, "samples": golden_samples, "split": "test"},
            "source": {"file": SOURCE_FILE, "pair": pair.config()},
            "num_parameters": pair.num_parameters(),
            "fit": {"recipe": fit["recipe"], "validation": fit["validation"], "wall_s": fit["wall_s"], "data": fit["data"]},
            "fp16": fp16_info,
            "int8": int8_info,
            "tools": {"stamp": __version__, "torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__},
        }
        if triton:
            manifest_for_triton = Manifest.model_validate(manifest_data)
            for rel, (text, source) in triton_files(name, manifest_for_triton.models).items():
                if text is not None:
                    write_text(tmp / rel, text)
                else:
                    (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(tmp / source, tmp / rel)
                    os.chmod(tmp / rel, 0o644)
                files[rel] = sha256_file(tmp / rel)
        manifest = Manifest.model_validate(manifest_data)  # validated on write
        write_text(tmp / MANIFEST, manifest.to_json())
        if sign_key is not None:
            stage("signing")
            from ..pack.signing import sign_pack

            sign_pack(tmp, sign_key)
    return manifest
