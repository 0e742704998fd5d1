"""The Open Inference Protocol (KServe v2) rules for a pack's models, without a server (no torch, no transport).

What ``stamp serve`` (the KServe ModelServer of :mod:`stamp_deploy.serve`) checks
before a model runs, kept free of any server library so the vehicle side never
needs one: which models a pack is served as (:data:`ROLES`), their tensor
metadata, a REST body split into its JSON and the bytes of the binary tensor
data extension (its header length ASCII decimal digits only), each input
tensor's datatype and shape checked whatever the transport and decoded from
JSON or raw little-endian bytes, and an input's name, datatype and shape
against the pack manifest. A refusal is a :class:`ProtocolError`, always the
client's fault (400 over REST, ``INVALID_ARGUMENT`` over gRPC). The rules are
described in ``docs/formats/serving.md``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..pack.io import DTYPES, SERVED_ROLES
from ..pack.manifest import TensorInfo
from ..pack.triton import MAX_BATCH

__all__ = [
    "ROLES",
    "HEADER_LENGTH",
    "DATATYPES",
    "ProtocolError",
    "Tensor",
    "model_names",
    "tensor_metadata",
    "header_length",
    "split_body",
    "check_tensor",
    "request_tensors",
    "check_input",
    "check_outputs",
    "check_binary_flag",
]

ROLES = SERVED_ROLES  # each pack P is served as P.adapter and P.reverter
HEADER_LENGTH = "Inference-Header-Content-Length"
# KServe v2 datatypes of fixed size, decoded so that a wrong one is refused by name (BYTES is not served)
DATATYPES: dict[str, np.dtype] = {
    name: np.dtype(t)
    for name, t in (
        ("BOOL", np.bool_),
        ("UINT8", np.uint8),
        ("UINT16", np.uint16),
        ("UINT32", np.uint32),
        ("UINT64", np.uint64),
        ("INT8", np.int8),
        ("INT16", np.int16),
        ("INT32", np.int32),
        ("INT64", np.int64),
        ("FP16", np.float16),
        ("FP32", np.float32),
        ("FP64", np.float64),
    )
}
# a header length is ASCII decimal digits only (int() would also take '+5', ' 5 ', '5_0', '¹²' or other Unicode digits);
# 20 digits hold any size a body can have, and bound the work before the number is compared with the body
_DECIMAL = re.compile(r"[0-9]{1,20}")


class ProtocolError(ValueError):
    """A request the protocol refuses; the message says what is wrong and where."""


@dataclass(frozen=True)
class Tensor:
    """One decoded input tensor of a request."""

    name: str
    datatype: str
    shape: list[int]
    array: np.ndarray


def model_names(pack_name: str) -> list[str]:
    """The model names under which a pack is served."""
    return [f"{pack_name}.{role}" for role in ROLES]


def tensor_metadata(t: TensorInfo) -> dict:
    """A manifest tensor as KServe v2 model metadata (``-1``: any batch)."""
    return {"name": t.name, "datatype": DTYPES[t.dtype].kserve, "shape": list(t.shape)}


# -- the REST body ---------------------------------------------------------------------------------


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _parameters(obj: dict, where: str) -> dict:
    params = obj.get("parameters", {})
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ProtocolError(f"{where}: 'parameters' must be a JSON object")
    return params


def _quoted(text: str, limit: int = 40) -> str:
    """``text`` for an error message: its repr, cut to ``limit`` characters (a header can be long)."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


def header_length(value: str, body_bytes: int) -> int:
    """The number an ``Inference-Header-Content-Length`` header gives: ASCII decimal digits, at most the body."""
    if not _DECIMAL.fullmatch(value):
        raise ProtocolError(
            f"{HEADER_LENGTH}: {_quoted(value)} is not a length: ASCII decimal digits 0-9 only, "
            f"no sign, space or other characters"
        )
    n = int(value)
    if n > body_bytes:
        raise ProtocolError(f"{HEADER_LENGTH}: {n} is more than the {body_bytes} byte request body")
    return n


def split_body(body: bytes, header_value: str | None) -> tuple[dict, bytes]:
    """A REST inference body -> (its JSON object, the binary tail); ``header_value``: the
    Inference-Header-Content-Length header, None when the body is JSON only."""
    if header_value is None:
        json_part, tail = body, b""
    else:
        n = header_length(header_value, len(body))
        json_part, tail = body[:n], body[n:]
    try:
        request = json.loads(json_part)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ProtocolError(f"malformed inference request JSON: {exc}") from None
    if not isinstance(request, dict):
        raise ProtocolError("the inference request must be a JSON object")
    return request, tail


# -- input tensors ---------------------------------------------------------------------------------


def check_tensor(name: str, datatype: str, shape: list[int], parameters: Mapping) -> np.dtype:
    """An input tensor's header by the protocol's rules, whatever the transport: a served datatype (its numpy dtype
    is returned), a shape of non-negative dimensions, no shared memory. The model's own shape is checked later
    (:func:`check_input`)."""
    where = f"input {name!r}"
    if not isinstance(datatype, str) or datatype not in DATATYPES:
        raise ProtocolError(f"{where}: datatype {datatype!r} is not served (one of {', '.join(DATATYPES)})")
    if not all(_is_int(d) and d >= 0 for d in shape):
        raise ProtocolError(f"{where}: 'shape' must be a list of non-negative integers, got {list(shape)!r}")
    if "shared_memory_region" in parameters:
        raise ProtocolError(f"{where}: shared memory is not supported by this server")
    return DATATYPES[datatype]


def _header(tensor: Any, k: int) -> tuple[str, str, list[int], np.dtype]:
    """An input's name, datatype, shape and numpy dtype, each checked for its form."""
    if not isinstance(tensor, dict):
        raise ProtocolError(f"inputs[{k}] must be a tensor object")
    name, datatype, shape = tensor.get("name"), tensor.get("datatype"), tensor.get("shape")
    if not isinstance(name, str):
        raise ProtocolError(f"inputs[{k}]: 'name' must be a string, got {name!r}")
    if not isinstance(shape, list):
        raise ProtocolError(f"input {name!r}: 'shape' must be a list of non-negative integers, got {shape!r}")
    return name, datatype, shape, check_tensor(name, datatype, shape, _parameters(tensor, f"input {name!r}"))


def _json_array(tensor: dict, where: str, shape: list[int], dtype: np.dtype) -> np.ndarray:
    """The tensor from its JSON ``data`` (a flat or nested list of numbers)."""
    if "data" not in tensor:
        raise ProtocolError(f"{where}: no 'data' and no binary_data_size")
    try:
        values = np.array(tensor["data"])
    except (ValueError, TypeError, OverflowError) as exc:
        raise ProtocolError(f"{where}: 'data' is not a (flat or nested) list of numbers: {exc}") from None
    if values.dtype.kind not in "biuf":
        raise ProtocolError(f"{where}: 'data' must hold numbers only")
    if values.size != math.prod(shape):
        raise ProtocolError(f"{where}: 'data' has {values.size} values, shape {shape} needs {math.prod(shape)}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf: refused by the engine
        return values.reshape(shape).astype(dtype)


def _binary_sizes(inputs: list, tail: bytes, binary: bool) -> list[int | None]:
    """Each input's ``binary_data_size`` (None: JSON data), checked to add up to the bytes after the JSON."""
    sizes: list[int | None] = []
    for k, tensor in enumerate(inputs):
        params = _parameters(tensor, f"inputs[{k}]") if isinstance(tensor, dict) else {}
        size = params.get("binary_data_size")
        if size is not None:
            where = f"input {tensor.get('name')!r}"
            if not _is_int(size) or size < 0:
                raise ProtocolError(f"{where}: binary_data_size must be a non-negative integer, got {size!r}")
            if not binary:
                raise ProtocolError(f"{where} declares binary_data_size but the request has no {HEADER_LENGTH} header")
            if "data" in tensor:
                raise ProtocolError(f"{where}: give either 'data' or binary_data_size, not both")
        sizes.append(size)
    total = sum(s for s in sizes if s is not None)
    if total != len(tail):
        raise ProtocolError(
            f"binary data sizes ({total} bytes) do not add up to the {len(tail)} bytes after the JSON header"
        )
    return sizes


def request_tensors(request: dict, tail: bytes, binary: bool) -> list[Tensor]:
    """Every input of a REST request, from its JSON data or its share of ``tail`` (binary tensor data extension,
    raw little-endian bytes in the order of the inputs); ``binary``: the request had the header-length header."""
    inputs = request.get("inputs")
    if not isinstance(inputs, list):
        raise ProtocolError("'inputs' must be a list of tensor objects")
    sizes, offset, out = _binary_sizes(inputs, tail, binary), 0, []
    for k, (tensor, size) in enumerate(zip(inputs, sizes)):
        name, datatype, shape, dtype = _header(tensor, k)
        where = f"input {name!r}"
        if size is None:
            array = _json_array(tensor, where, shape, dtype)
        else:
            if size != math.prod(shape) * dtype.itemsize:
                raise ProtocolError(
                    f"{where}: binary_data_size {size} does not match shape {shape} of {datatype} "
                    f"({math.prod(shape) * dtype.itemsize} bytes)"
                )
            array = np.frombuffer(tail, dtype=dtype.newbyteorder("<"), count=math.prod(shape), offset=offset).reshape(
                shape
            )
            offset += size
        out.append(Tensor(name, datatype, shape, array))
    return out


# -- against the manifest --------------------------------------------------------------------------


def _expected_shape(want: TensorInfo) -> str:
    """The shape a model's input must have, as an error names it: ``[1..MAX_BATCH, C, H, W]`` when dynamic."""
    batch = f"1..{MAX_BATCH}" if want.shape[0] == -1 else str(want.shape[0])
    return f"[{', '.join([batch, *map(str, want.shape[1:])])}]"


def check_input(model: str, want: TensorInfo, names: list[str], datatype: str, shape: list[int]) -> None:
    """A request's inputs (``names``; the first one's ``datatype`` and ``shape``) against the model's one input:
    its name, the manifest's datatype (nothing is converted) and shape, batch 1..MAX_BATCH when dynamic."""
    for name in names:
        if name != want.name:
            raise ProtocolError(f"unexpected input {name!r} for model {model!r} (its input: {want.name!r})")
    if not names:
        raise ProtocolError(f"missing input {want.name!r} for model {model!r}")
    if len(names) > 1:
        raise ProtocolError(f"input {want.name!r} given {len(names)} times")
    where = f"input {want.name!r}"
    kserve = DTYPES[want.dtype].kserve
    if datatype != kserve:
        raise ProtocolError(f"{model}: {where} must have datatype {kserve}, got {datatype!r}")
    shape = list(shape)
    if len(shape) != len(want.shape):  # a scalar (shape []) included: refused before any dimension is read
        n = len(shape)
        got = "[] (a scalar)" if not n else f"{shape} ({n} dimension{'s' * (n != 1)}, not {len(want.shape)})"
        raise ProtocolError(f"{model}: {where} must have shape {_expected_shape(want)}, got {got}")
    batch_ok = 1 <= shape[0] <= MAX_BATCH if want.shape[0] == -1 else shape[0] == want.shape[0]
    if shape[1:] != list(want.shape[1:]) or not batch_ok:
        raise ProtocolError(f"{model}: {where} must have shape {_expected_shape(want)}, got {shape}")


def check_outputs(model: str, want: TensorInfo, names: list[str]) -> None:
    """The outputs a request asks for (none: every output) must be the model's one output."""
    for name in names:
        if name != want.name:
            raise ProtocolError(f"unknown output {name!r} for model {model!r} (its output: {want.name!r})")


def check_binary_flag(where: str, parameters: dict, key: str) -> None:
    """A binary-data switch (``binary_data`` of an output, ``binary_data_output`` of a request) is a boolean."""
    if not isinstance(parameters.get(key, False), bool):
        raise ProtocolError(f"{where}: parameters.{key} must be true or false, got {parameters[key]!r}")
