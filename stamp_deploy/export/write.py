"""Writing a pack (the last of export's three steps, after :mod:`.make` and :mod:`.check`).

The pack is assembled in a temporary folder beside its destination and
renamed into place only when complete (and signed, if asked), so a failed or
interrupted export leaves no half pack behind and an existing pack is
replaced in one step. The manifest is validated before it is written.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import onnxruntime
import torch
from safetensors.numpy import save_file

from ..atomic import atomic_dir, sha256_file, write_bytes, write_text
from ..pack.manifest import MANIFEST, PACK_NAME, SCHEMA_VERSION, Manifest, PackError
from ..pack.triton import triton_files
from ..version import __version__
from .make import FittedPair, PackModels

__all__ = [
    "GOLDEN_FILE",
    "SOURCE_FILE",
    "check_pack_name",
    "check_sign_key",
    "created_now",
    "tool_versions",
    "save_golden",
    "write_pack",
]

GOLDEN_FILE = "golden.safetensors"
SOURCE_FILE = "source/pair.safetensors"


def check_pack_name(name: str) -> str:
    if not PACK_NAME.match(name):
        raise PackError(f"pack name {name!r}: use letters, digits, '_', '.', '-' (at most 128)")
    return name


def check_sign_key(sign_key: str | Path | None) -> None:
    if sign_key is not None and not Path(sign_key).is_file():
        raise FileNotFoundError(f"{sign_key}: no such signing key (make one with `stamp keys generate`)")


def created_now() -> str:
    """A manifest's ``created``: now, UTC, to the second."""
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def tool_versions() -> dict[str, str]:
    """A manifest's ``tools``."""
    return {
        "stamp": __version__,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
    }


def save_golden(path: Path, golden: dict[str, np.ndarray]) -> None:
    save_file({k: np.ascontiguousarray(v) for k, v in golden.items()}, str(path))


def _pack_files(tmp: Path, made: PackModels, fit_dir: Path) -> dict[str, str]:
    """Models, golden samples and the pair's source weights into ``tmp``; ``{relative path: sha256}``."""
    files: dict[str, str] = {}
    for key, e in made.entries.items():
        write_bytes(tmp / e["file"], made.blobs[key])
        files[e["file"]] = e["sha256"]
    save_golden(tmp / GOLDEN_FILE, made.golden)
    (tmp / "source").mkdir()
    shutil.copyfile(fit_dir / "pair.safetensors", tmp / SOURCE_FILE)
    for rel in (GOLDEN_FILE, SOURCE_FILE):
        os.chmod(tmp / rel, 0o644)
        files[rel] = sha256_file(tmp / rel)
    return files


def _manifest_data(loaded: FittedPair, made: PackModels, name: str, group: str, files: dict[str, str]) -> dict:
    card, fit, agent, protocol = loaded.card, loaded.fit, loaded.agent, loaded.protocol
    return {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "group": group,
        "created": created_now(),
        "protocol": {
            "name": card.name,
            "id": card.protocol["id"],
            "version": card.protocol["version"],
            "weights_sha256": card.protocol["weights_sha256"],
            "feature_spec": protocol.feature_spec.to_dict(),
        },
        "agent": {
            "ref": fit["agent"]["ref"],
            "model_sha256": fit["agent"]["sha256"],
            "feature_spec": agent.feature_spec.to_dict(),
            "task": getattr(agent, "task", None),
            "main_metric": agent.main_metric,
        },
        "models": made.entries,
        "files": files,
        "golden": {"file": GOLDEN_FILE, "samples": len(made.golden["adapter.input"]), "split": made.golden_split},
        "source": {"file": SOURCE_FILE, "pair": loaded.pair.config()},
        "num_parameters": loaded.pair.num_parameters(),
        "fit": {"recipe": fit["recipe"], "validation": fit["validation"], "wall_s": fit["wall_s"], "data": fit["data"]},
        "fp16": made.records.get("fp16"),
        "int8": made.records.get("int8"),
        "guard": made.guard,
        "tools": tool_versions(),
    }


def _triton_files(tmp: Path, name: str, data: dict) -> None:
    """The Triton model repository layout of the fp32 models, listed in ``data["files"]``."""
    for rel, (text, source) in triton_files(name, Manifest.model_validate(data).models).items():
        if text is not None:
            write_text(tmp / rel, text)
        else:
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp / source, tmp / rel)
            os.chmod(tmp / rel, 0o644)
        data["files"][rel] = sha256_file(tmp / rel)


def write_pack(
    out_dir: str | Path,
    loaded: FittedPair,
    made: PackModels,
    name: str,
    group: str,
    triton: bool = False,
    sign_key: str | Path | None = None,
    stage: Callable[[str], None] | None = None,
) -> Manifest:
    """The pack folder ``out_dir`` of ``made`` (checked twins only), with a Triton layout and a signature
    if asked; returns its manifest."""
    stage = stage or (lambda msg: None)
    check_pack_name(name)
    check_sign_key(sign_key)
    unchecked = [twin for twin, record in made.records.items() if "task_metric" not in record]
    if unchecked:
        raise PackError(
            f"{name}: {', '.join(unchecked)} twins were not checked (export.check.check_twin); not writing them"
        )
    with atomic_dir(out_dir) as tmp:  # the pack appears whole or not at all
        stage("writing the pack")
        data = _manifest_data(loaded, made, name, group, _pack_files(tmp, made, loaded.fit_dir))
        if triton:
            _triton_files(tmp, name, data)
        manifest = Manifest.model_validate(data)  # validated on write
        write_text(tmp / MANIFEST, manifest.to_json())
        if sign_key is not None:
            stage("signing")
            from ..pack.signing import sign_pack

            sign_pack(tmp, sign_key)
    return manifest
