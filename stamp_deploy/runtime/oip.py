"""The Open Inference Protocol (KServe v2) over an :class:`Engine`, without the transport (no torch).

What a request means and what is answered, independent of HTTP plumbing: the
model repository (which packs are known and where they live), request parsing
and validation (JSON, the binary tensor data extension, ``Content-Encoding``),
input checks against the pack manifests, the requested outputs, and the server,
model and config documents. A refusal is an :class:`HTTPError` carrying its
HTTP status. :mod:`stamp_deploy.runtime.server` carries these over HTTP; the
endpoints and rules are described in ``docs/formats/serving.md``.
"""

from __future__ import annotations

import json
import math
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..pack.manifest import PackError, TensorInfo, load_manifest
from ..pack.io import DTYPES, PAIR, dtype_of_numpy
from ..pack.triton import MAX_BATCH, PLATFORM, served_config
from ..version import __version__
from .engine import Engine, EngineError

__all__ = [
    "ROLES",
    "VERSION",
    "EXTENSIONS",
    "HEADER_LENGTH",
    "HTTPError",
    "InferenceProtocol",
    "Repository",
    "decompress",
    "model_names",
]

ROLES = PAIR.roles
VERSION = "1"
EXTENSIONS = ["binary_tensor_data", "model_repository"]
HEADER_LENGTH = "Inference-Header-Content-Length"


def model_names(pack_name: str) -> list[str]:
    """The model names under which a pack is served."""
    return [f"{pack_name}.{role}" for role in ROLES]


class HTTPError(Exception):
    """A request refused with ``status`` and a KServe error body; ``close``: drop the connection after."""

    def __init__(self, status: int, message: str, close: bool = False):
        super().__init__(message)
        self.status = status
        self.message = message
        self.close = close


# -- the model repository: which packs this server knows, and where they live ---------------------------

class Repository:
    """Pack name -> pack folder, for every pack this server has seen loaded in its engine.

    Packs loaded into the engine directly (before or after the server was made)
    are picked up on every request, so ``load`` can bring back any pack that was
    ever served, from the folder it was (last) loaded from.
    """

    def __init__(self, engine: Engine):
        self.engine = engine
        self._dirs: dict[str, Path] = {}
        self._lock = threading.Lock()
        self.sync()

    def sync(self) -> dict[str, Path]:
        with self._lock:
            for pack in self.engine.packs.values():
                self._dirs[pack.name] = pack.path
            return dict(self._dirs)

    def pack_name(self, name: str) -> str:
        """A pack or model name -> the known pack it names; unknown names are refused (400)."""
        dirs = self.sync()
        if name in dirs:
            return name
        pack, dot, role = name.rpartition(".")
        if dot and role in ROLES and pack in dirs:
            return pack
        raise HTTPError(400, f"unknown model or pack {name!r} (known packs: {', '.join(sorted(dirs)) or 'none'})")

    def load(self, name: str) -> None:
        pack = self.pack_name(name)
        path = self.sync()[pack]
        try:
            found = load_manifest(path).name
            if found != pack:
                raise PackError(f"{path}: now holds pack {found!r}, not {pack!r}")
            self.engine.load(path)
        except (PackError, EngineError, OSError) as exc:
            raise HTTPError(400, f"failed to load {pack!r}: {exc}") from None

    def unload(self, name: str) -> None:
        pack = self.pack_name(name)
        try:
            self.engine.unload(pack)
        except EngineError:
            pass  # known but already unloaded: unloading is idempotent, as in Triton

    def index(self, ready_only: bool = False) -> list[dict]:
        dirs = self.sync()
        loaded = self.engine.packs
        out = []
        for pack in sorted(dirs):
            for model in model_names(pack):
                if pack in loaded:
                    out.append({"name": model, "version": VERSION, "state": "READY"})
                elif not ready_only:
                    out.append({"name": model, "version": VERSION, "state": "UNAVAILABLE", "reason": "unloaded"})
        return out


# -- models and their documents --------------------------------------------------------------------

@dataclass(frozen=True)
class _Model:
    name: str
    pack: str
    role: str
    input: TensorInfo
    output: TensorInfo


def _tensor_metadata(t: TensorInfo) -> dict:
    return {"name": t.name, "datatype": DTYPES[t.dtype].kserve, "shape": list(t.shape)}


def _metadata(model: _Model) -> dict:
    return {"name": model.name, "versions": [VERSION], "platform": PLATFORM,
            "inputs": [_tensor_metadata(model.input)], "outputs": [_tensor_metadata(model.output)]}


def _config(model: _Model) -> dict:
    """The model's Triton config, from the same description as a pack's config.pbtxt (:mod:`stamp_deploy.pack.triton`)."""
    return served_config(model.name, model.input, model.output)


# -- request parsing -------------------------------------------------------------------------------

def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _parameters(obj: dict, where: str) -> dict:
    params = obj.get("parameters", {})
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise HTTPError(400, f"{where}: 'parameters' must be a JSON object")
    return params


def decompress(body: bytes, encoding: str, limit: int) -> bytes:
    """Undo a gzip/deflate Content-Encoding, refusing (413) more than ``limit`` bytes out."""
    if encoding in ("", "identity"):
        return body
    if encoding not in ("gzip", "deflate"):
        raise HTTPError(415, f"Content-Encoding {encoding!r} is not supported (gzip, deflate, identity)")
    d = zlib.decompressobj(wbits=31 if encoding == "gzip" else 15)
    try:
        out = d.decompress(body, limit + 1)
    except zlib.error as exc:
        raise HTTPError(400, f"request body is not valid {encoding} data: {exc}") from None
    if len(out) > limit or d.unconsumed_tail:
        raise HTTPError(413, f"decompressed request body is over the {limit} byte limit")
    if not d.eof:
        raise HTTPError(400, f"request body is truncated {encoding} data")
    return out


def _parse_json(data: bytes, what: str) -> Any:
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise HTTPError(400, f"malformed {what}: {exc}") from None


def _json_object(body: bytes, what: str) -> dict | None:
    """An optional JSON-object request body (None when the body is blank)."""
    if not body.strip():
        return None
    req = _parse_json(body, f"{what} request")
    if not isinstance(req, dict):
        raise HTTPError(400, f"the {what} request must be a JSON object")
    return req


def _infer_request(body: bytes, header_length: str | None) -> tuple[dict, bytes]:
    """Split an inference request body into its JSON object and the binary tail."""
    if header_length is None:
        json_part, tail = body, b""
    else:
        text = header_length.strip()
        if not text.isdigit():
            raise HTTPError(400, f"{HEADER_LENGTH}: {header_length!r} is not a non-negative integer")
        n = int(text)
        if n > len(body):
            raise HTTPError(400, f"{HEADER_LENGTH}: {n} is more than the {len(body)} byte request body")
        json_part, tail = body[:n], body[n:]
    request = _parse_json(json_part, "inference request JSON")
    if not isinstance(request, dict):
        raise HTTPError(400, "the inference request must be a JSON object")
    return request, tail


# -- the input tensor ------------------------------------------------------------------------------

def _input_tensor(model: _Model, request: dict) -> dict:
    """The request's one entry of ``inputs``, which must name the model's input."""
    want = model.input
    inputs = request.get("inputs")
    if not isinstance(inputs, list) or not all(isinstance(t, dict) for t in inputs):
        raise HTTPError(400, "'inputs' must be a list of tensor objects")
    names = [t.get("name") for t in inputs]
    for name in names:
        if name != want.name:
            raise HTTPError(400, f"unexpected input {name!r} for model {model.name!r} (its input: {want.name!r})")
    if not inputs:
        raise HTTPError(400, f"missing input {want.name!r} for model {model.name!r}")
    if len(inputs) > 1:
        raise HTTPError(400, f"input {want.name!r} given {len(inputs)} times")
    return inputs[0]


def _input_type_and_shape(model: _Model, tensor: dict, where: str) -> tuple[str, list[int]]:
    """The tensor's datatype and shape, which must be the manifest's (batch 1..MAX_BATCH if dynamic)."""
    want = model.input
    datatype, shape = tensor.get("datatype"), tensor.get("shape")
    if datatype != DTYPES[want.dtype].kserve:
        raise HTTPError(400, f"{model.name}: {where} must have datatype {DTYPES[want.dtype].kserve}, got {datatype!r}")
    if not isinstance(shape, list) or not all(_is_int(d) and d >= 0 for d in shape):
        raise HTTPError(400, f"{where}: 'shape' must be a list of non-negative integers, got {shape!r}")
    if len(shape) != 4 or shape[1:] != want.shape[1:] or not (
            1 <= shape[0] <= MAX_BATCH if want.shape[0] == -1 else shape[0] == want.shape[0]):
        batch = f"1..{MAX_BATCH}" if want.shape[0] == -1 else str(want.shape[0])
        dims = ", ".join(map(str, want.shape[1:]))
        raise HTTPError(400, f"{model.name}: {where} must have shape [{batch}, {dims}], got {shape}")
    return datatype, shape


def _binary_input(tensor: dict, params: dict, where: str, datatype: str, shape: list[int], dtype: np.dtype,
                  tail: bytes, binary_expected: bool) -> np.ndarray:
    """The tensor from the raw little-endian bytes after the JSON (binary tensor data extension)."""
    count = math.prod(shape)
    size = params["binary_data_size"]
    if not _is_int(size) or size < 0:
        raise HTTPError(400, f"{where}: binary_data_size must be a non-negative integer, got {size!r}")
    if not binary_expected:
        raise HTTPError(400, f"{where} declares binary_data_size but the request has no {HEADER_LENGTH} header")
    if "data" in tensor:
        raise HTTPError(400, f"{where}: give either 'data' or binary_data_size, not both")
    if size != len(tail):
        raise HTTPError(400, f"binary data sizes ({size} bytes) do not add up to the {len(tail)} bytes after the JSON header")
    if size != count * dtype.itemsize:
        raise HTTPError(400, f"{where}: binary_data_size {size} does not match shape {shape} of {datatype} "
                             f"({count * dtype.itemsize} bytes)")
    x = np.frombuffer(tail, dtype=dtype.newbyteorder("<")).reshape(shape)
    return x if x.dtype == dtype else x.astype(dtype)


def _json_input(tensor: dict, where: str, datatype: str, shape: list[int], dtype: np.dtype, tail: bytes) -> np.ndarray:
    """The tensor from its JSON ``data`` (a flat or nested list of numbers)."""
    count = math.prod(shape)
    if tail:
        raise HTTPError(400, f"binary data sizes (0 bytes) do not add up to the {len(tail)} bytes after the JSON header")
    if "data" not in tensor:
        raise HTTPError(400, f"{where}: no 'data' and no binary_data_size")
    try:
        values = np.array(tensor["data"])
    except (ValueError, TypeError, OverflowError) as exc:
        raise HTTPError(400, f"{where}: 'data' is not a (flat or nested) list of numbers: {exc}") from None
    if values.dtype.kind not in "iuf":
        raise HTTPError(400, f"{where}: 'data' must hold numbers only for {datatype}")
    if values.size != count:
        raise HTTPError(400, f"{where}: 'data' has {values.size} values, shape {shape} needs {count}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf: refused by the engine
        return values.reshape(shape).astype(dtype)


def _input_array(model: _Model, request: dict, tail: bytes, binary_expected: bool) -> np.ndarray:
    """The request's one input tensor, checked against the model's manifest entry."""
    tensor = _input_tensor(model, request)
    where = f"input {model.input.name!r}"
    datatype, shape = _input_type_and_shape(model, tensor, where)
    params = _parameters(tensor, where)
    if "shared_memory_region" in params:
        raise HTTPError(400, f"{where}: shared memory is not supported by this server")
    dtype = DTYPES[model.input.dtype].numpy
    if "binary_data_size" in params:
        return _binary_input(tensor, params, where, datatype, shape, dtype, tail, binary_expected)
    return _json_input(tensor, where, datatype, shape, dtype, tail)


# -- the outputs -----------------------------------------------------------------------------------

def _requested_output(model: _Model, t: dict, default_binary: bool) -> tuple[str, bool]:
    name = t.get("name")
    if name != model.output.name:
        raise HTTPError(400, f"unknown output {name!r} for model {model.name!r} (its output: {model.output.name!r})")
    p = _parameters(t, f"output {name!r}")
    if "shared_memory_region" in p:
        raise HTTPError(400, f"output {name!r}: shared memory is not supported by this server")
    if p.get("classification"):
        raise HTTPError(400, f"output {name!r}: classification is not supported by this server")
    binary = p.get("binary_data", default_binary)
    if not isinstance(binary, bool):
        raise HTTPError(400, f"output {name!r}: binary_data must be true or false, got {binary!r}")
    return name, binary


def _requested_outputs(model: _Model, request: dict) -> list[tuple[str, bool]]:
    """[(output name, as binary)] in the order asked (default: every output)."""
    params = _parameters(request, "request")
    default_binary = params.get("binary_data_output", False)
    if not isinstance(default_binary, bool):
        raise HTTPError(400, f"parameters.binary_data_output must be true or false, got {default_binary!r}")
    outputs = request.get("outputs")
    if outputs is None or outputs == []:
        return [(model.output.name, default_binary)]
    if not isinstance(outputs, list) or not all(isinstance(t, dict) for t in outputs):
        raise HTTPError(400, "'outputs' must be a list of objects")
    return [_requested_output(model, t, default_binary) for t in outputs]


def _infer_response(model: _Model, request: dict, outputs: list[tuple[str, bool]],
                    y: np.ndarray) -> tuple[bytes, dict[str, str]]:
    """The response body (JSON, then the binary outputs) and its Content-Type and header-length headers."""
    y = np.ascontiguousarray(y, dtype=y.dtype.newbyteorder("<"))
    sent = dtype_of_numpy(y.dtype)
    if sent is None:
        raise RuntimeError(f"{model.name}: the model returned {y.dtype}, which this server cannot send")
    datatype = sent.kserve
    response: dict[str, Any] = {"model_name": model.name, "model_version": VERSION}
    if "id" in request:
        response["id"] = request["id"]
    response["outputs"], blobs = [], []
    for name, binary in outputs:
        out: dict[str, Any] = {"name": name, "datatype": datatype, "shape": list(y.shape)}
        if binary:
            blob = y.tobytes()
            out["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            out["data"] = y.ravel().tolist()
        response["outputs"].append(out)
    head = json.dumps(response, separators=(",", ":")).encode()
    if not blobs:
        return head, {"Content-Type": "application/json"}
    return b"".join([head, *blobs]), {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(head))}


# -- the protocol operations -----------------------------------------------------------------------

class InferenceProtocol:
    """The KServe v2 operations on an engine's packs: each returns a JSON document (or bytes), or raises
    :class:`HTTPError`. Transport-free: the HTTP server maps routes onto these methods."""

    def __init__(self, engine: Engine, repository: Repository | None = None):
        self.engine = engine
        self.repository = Repository(engine) if repository is None else repository

    def server_metadata(self) -> dict:
        return {"name": "stamp", "version": __version__, "extensions": EXTENSIONS}

    def repository_index(self, body: bytes) -> list[dict]:
        """Every model; a body ``{"ready": true}`` asks for the READY ones only."""
        req = _json_object(body, "repository index")
        ready_only = False if req is None else bool(req.get("ready", False))
        return self.repository.index(ready_only)

    def repository_action(self, action: str, name: str, body: bytes) -> None:
        """``load`` or ``unload`` the pack ``name`` names (a pack or either of its model names)."""
        req = _json_object(body, f"repository {action}")
        if req is not None:
            params = _parameters(req, f"{action} request")
            if action == "load" and any(k == "config" or k.startswith("file:") for k in params):
                raise HTTPError(400, "loading with an override config or files is not supported: "
                                     "packs load from their folder")
        (self.repository.load if action == "load" else self.repository.unload)(name)

    def model(self, name: str) -> _Model:
        """The loaded model ``name``: 404 if no such model was ever served, 400 if its pack is unloaded."""
        pack_name, dot, role = name.rpartition(".")
        loaded = self.engine.packs
        if dot and role in ROLES and pack_name in loaded:
            entry = loaded[pack_name].entries[role]
            return _Model(name, pack_name, role, entry.input, entry.output)
        known = self.repository.sync()
        if dot and role in ROLES and pack_name in known:
            raise HTTPError(400, f"model {name!r} is not loaded (UNAVAILABLE); load it with "
                                 f"POST /v2/repository/models/{name}/load")
        served = [m for p in sorted(loaded) for m in model_names(p)]
        raise HTTPError(404, f"unknown model {name!r} (served: {', '.join(served) or 'none'})")

    def check_version(self, name: str, version: str) -> None:
        """Refuse (404) a version other than :data:`VERSION`; an unknown model is reported as such first."""
        if version != VERSION:
            self.model(name)
            raise HTTPError(404, f"model {name!r} has no version {version!r} (versions: {VERSION})")

    def metadata(self, name: str) -> dict:
        return _metadata(self.model(name))

    def config(self, name: str) -> dict:
        return _config(self.model(name))

    def infer(self, name: str, header_length: str | None, body: bytes) -> tuple[bytes, dict[str, str]]:
        """Run one inference request; ``header_length``: its Inference-Header-Content-Length, if any."""
        model = self.model(name)
        request, tail = _infer_request(body, header_length)
        outputs = _requested_outputs(model, request)
        x = _input_array(model, request, tail, binary_expected=header_length is not None)
        try:
            y = self.engine.run(model.pack, model.role, x)
        except EngineError as exc:  # wrong values (NaN) or shape, or the pack was unloaded meanwhile
            raise HTTPError(400, str(exc)) from None
        return _infer_response(model, request, outputs, y)
