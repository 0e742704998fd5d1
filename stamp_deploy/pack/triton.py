"""A pack laid out as a Triton model repository (no torch).

``triton/<pack>.adapter/config.pbtxt`` + ``triton/<pack>.adapter/1/model.onnx``
and the same for the reverter: the model names ``stamp serve`` also uses,
input/output names, data types and dims taken from the manifest.
"""

from __future__ import annotations

from .manifest import ModelEntry

__all__ = ["TRITON_DIR", "MAX_BATCH", "triton_config", "triton_files"]

TRITON_DIR = "triton"
MAX_BATCH = 8
_TYPES = {"float32": "TYPE_FP32", "float16": "TYPE_FP16"}


def _tensor(t) -> str:
    dims = t.shape[1:] if t.shape[0] == -1 else t.shape
    return f'  {{\n    name: "{t.name}"\n    data_type: {_TYPES[t.dtype]}\n    dims: [ {", ".join(str(d) for d in dims)} ]\n  }}'


def triton_config(model_name: str, entry: ModelEntry) -> str:
    """config.pbtxt (protobuf text format of Triton's ModelConfig) for one model."""
    batched = entry.input.shape[0] == -1
    return (
        f'name: "{model_name}"\n'
        'platform: "onnxruntime_onnx"\n'
        f"max_batch_size: {MAX_BATCH if batched else 0}\n"
        f"input [\n{_tensor(entry.input)}\n]\n"
        f"output [\n{_tensor(entry.output)}\n]\n"
        "instance_group [\n  {\n    kind: KIND_CPU\n    count: 1\n  }\n]\n"
    )


def triton_files(pack_name: str, models: dict[str, ModelEntry]) -> dict[str, tuple[str, str | None]]:
    """{relative path: (config text, None) or (None, source model file)} for the fp32 adapter and reverter."""
    out: dict[str, tuple[str | None, str | None]] = {}
    for role in ("adapter", "reverter"):
        name = f"{pack_name}.{role}"
        out[f"{TRITON_DIR}/{name}/config.pbtxt"] = (triton_config(name, models[role]), None)
        out[f"{TRITON_DIR}/{name}/1/model.onnx"] = (None, models[role].file)
    return out
