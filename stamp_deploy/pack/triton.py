"""A pack laid out as a Triton model repository (no torch).

``triton/<pack>.adapter/config.pbtxt`` + ``triton/<pack>.adapter/1/model.onnx``
and the same for the reverter: the model names ``stamp serve`` also uses,
input/output names, data types and dims taken from the manifest.

One description of a model's Triton config, :func:`model_config` (a
ModelConfig as data), is written two ways: as ``config.pbtxt`` in a pack
(:func:`triton_config`) and, completed with what Triton fills in when it loads
a model, as the JSON ``stamp serve`` answers to ``GET /v2/models/{model}/config``
(:func:`served_config`).
"""

from __future__ import annotations

from typing import Any

from .io import SERVED_ROLES, dtype
from .manifest import ModelEntry, TensorInfo

__all__ = [
    "TRITON_DIR",
    "MAX_BATCH",
    "PLATFORM",
    "model_config",
    "served_config",
    "to_pbtxt",
    "triton_config",
    "triton_files",
]

TRITON_DIR = "triton"
MAX_BATCH = 8
PLATFORM = "onnxruntime_onnx"
_ENUM_FIELDS = frozenset(
    {"data_type", "kind", "format"}
)  # enum-typed fields of Triton's ModelConfig: unquoted in text format


def _dims(t: TensorInfo) -> list[int]:
    """Triton's dims leave out the batch axis of a batched model."""
    return list(t.shape[1:] if t.shape[0] == -1 else t.shape)


def model_config(model_name: str, input: TensorInfo, output: TensorInfo) -> dict[str, Any]:
    """Triton's ModelConfig of one pack model, as data: the fields a pack sets."""
    batched = input.shape[0] == -1
    return {
        "name": model_name,
        "platform": PLATFORM,
        "max_batch_size": MAX_BATCH if batched else 0,
        "input": [{"name": input.name, "data_type": dtype(input.dtype).triton, "dims": _dims(input)}],
        "output": [{"name": output.name, "data_type": dtype(output.dtype).triton, "dims": _dims(output)}],
        "instance_group": [{"kind": "KIND_CPU", "count": 1}],
    }


def served_config(model_name: str, input: TensorInfo, output: TensorInfo) -> dict[str, Any]:
    """:func:`model_config` completed as Triton reports a loaded model's config (its HTTP/JSON form):
    the backend, each input's format (outputs have none in Triton's ModelConfig), the instance group's
    name and the version policy."""
    c = model_config(model_name, input, output)
    with_format = lambda t: {"name": t["name"], "data_type": t["data_type"], "format": "FORMAT_NONE", "dims": t["dims"]}  # noqa: E731
    return {
        "name": c["name"],
        "platform": c["platform"],
        "backend": "onnxruntime",
        "max_batch_size": c["max_batch_size"],
        "input": [with_format(t) for t in c["input"]],
        "output": c["output"],
        "instance_group": [{"name": model_name, **g} for g in c["instance_group"]],
        "version_policy": {"latest": {"num_versions": 1}},
    }


def _pbtxt_value(key: str, value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, str):
        return value if key in _ENUM_FIELDS else '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"config field {key!r}: cannot write {type(value).__name__} in protobuf text format")


def _pbtxt_fields(message: dict[str, Any], indent: str) -> list[str]:
    lines = []
    for key, value in message.items():
        if isinstance(value, dict):
            lines += [f"{indent}{key} {{", *_pbtxt_fields(value, indent + "  "), f"{indent}}}"]
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            blocks = ["\n".join([f"{indent}  {{", *_pbtxt_fields(v, indent + "    "), f"{indent}  }}"]) for v in value]
            lines += [f"{indent}{key} [", ",\n".join(blocks), f"{indent}]"]
        elif isinstance(value, list):
            lines.append(f"{indent}{key}: [ {', '.join(_pbtxt_value(key, v) for v in value)} ]")
        else:
            lines.append(f"{indent}{key}: {_pbtxt_value(key, value)}")
    return lines


def to_pbtxt(config: dict[str, Any]) -> str:
    """A ModelConfig given as data (:func:`model_config`) in protobuf text format."""
    return "\n".join(_pbtxt_fields(config, "")) + "\n"


def triton_config(model_name: str, entry: ModelEntry) -> str:
    """config.pbtxt (protobuf text format of Triton's ModelConfig) for one model."""
    return to_pbtxt(model_config(model_name, entry.input, entry.output))


def triton_files(pack_name: str, models: dict[str, ModelEntry]) -> dict[str, tuple[str, str | None]]:
    """{relative path: (config text, None) or (None, source model file)} for the fp32 adapter and reverter."""
    out: dict[str, tuple[str | None, str | None]] = {}
    for role in SERVED_ROLES:
        name = f"{pack_name}.{role}"
        out[f"{TRITON_DIR}/{name}/config.pbtxt"] = (triton_config(name, models[role]), None)
        out[f"{TRITON_DIR}/{name}/1/model.onnx"] = (None, models[role].file)
    return out
