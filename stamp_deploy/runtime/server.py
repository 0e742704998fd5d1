"""An HTTP inference server for loaded packs: the Open Inference Protocol (KServe v2) REST API (no torch).

A stock ``tritonclient.http.InferenceServerClient`` (or any KServe v2 client)
works against it unchanged. Standard library, numpy and the torch-free runtime
only: :class:`http.server.ThreadingHTTPServer`, HTTP/1.1 with keep-alive, one
thread per connection, every response with a ``Content-Length``.

Each loaded pack ``P`` is served as two models, ``P.adapter`` and
``P.reverter`` (the names of the pack's Triton layout, see
:mod:`stamp_deploy.pack.triton`), each with the single version ``1``.

Endpoints (``{model}`` is a model name; ``/versions/1`` may follow it)::

    GET  /v2                                  server metadata (name, version, extensions)
    GET  /v2/health/live                      200, empty body
    GET  /v2/health/ready                     200, empty body
    GET  /v2/models/{model}                   model metadata: inputs/outputs with datatype and shape (-1: any batch)
    GET  /v2/models/{model}/ready             200 if loaded (empty body), else an error
    GET  /v2/models/{model}/config            Triton-style model configuration (JSON)
    POST /v2/models/{model}/infer             inference, JSON and/or binary tensor data
    POST /v2/repository/index                 every model, READY or UNAVAILABLE (body {"ready": true}: READY only)
    POST /v2/repository/models/{name}/load    (re)load a pack from the folder it was first loaded from
    POST /v2/repository/models/{name}/unload  unload a pack (both of its models)

For ``load``/``unload``, ``{name}`` is a pack name or either of its model names;
a pack is always loaded and unloaded as a whole.

Inference requests follow the KServe v2 JSON schema. With the *binary tensor
data* extension, an ``Inference-Header-Content-Length: N`` header says that the
body is N bytes of JSON followed by the raw little-endian bytes of the inputs
that declare ``parameters.binary_data_size``, in their order. An output is
returned as binary data when its request entry says
``"parameters": {"binary_data": true}``, or, failing that, when the request's
``parameters.binary_data_output`` is true; the response then carries
``Inference-Header-Content-Length`` (the JSON length), ``Content-Type:
application/octet-stream`` and the raw output bytes after the JSON. Request
bodies may be gzip- or deflate-compressed (``Content-Encoding``); responses
are not compressed.

Input datatypes must equal the manifest's (``FP32`` or ``FP16``; nothing is
converted), the shape must be ``[N, C, H, W]`` with the manifest's C, H, W and
``1 <= N <=`` :data:`~stamp_deploy.pack.triton.MAX_BATCH` (the limit the pack's
Triton configuration declares), and the values finite. Every refused request
is answered with a 4xx status and the KServe error body ``{"error": "..."}``
(unknown model: 404; model known but unloaded: 400; body over the limit: 413,
decided from ``Content-Length`` before the body is read); an unexpected failure
is a 500 with the same body. No request takes down the server or other clients.
"""

from __future__ import annotations

import http.server
import json
import logging
import math
import socket
import threading
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np

from .. import __version__
from ..pack.manifest import PackError, TensorInfo, load_manifest
from ..pack.triton import MAX_BATCH
from .engine import Engine, EngineError

__all__ = ["DEFAULT_MAX_BODY_BYTES", "ROLES", "HTTPError", "Repository", "StampServer", "model_names"]

log = logging.getLogger(__name__)

DEFAULT_MAX_BODY_BYTES = 64 << 20
ROLES = ("adapter", "reverter")
VERSION = "1"
EXTENSIONS = ["binary_tensor_data", "model_repository"]
HEADER_LENGTH = "Inference-Header-Content-Length"
_DATATYPES = {"float32": "FP32", "float16": "FP16"}
_TRITON_TYPES = {"float32": "TYPE_FP32", "float16": "TYPE_FP16"}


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


# -- models ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Model:
    name: str
    pack: str
    role: str
    input: TensorInfo
    output: TensorInfo


def _tensor_metadata(t: TensorInfo) -> dict:
    return {"name": t.name, "datatype": _DATATYPES[t.dtype], "shape": list(t.shape)}


def _tensor_config(t: TensorInfo) -> dict:
    dims = t.shape[1:] if t.shape[0] == -1 else t.shape
    return {"name": t.name, "data_type": _TRITON_TYPES[t.dtype], "format": "FORMAT_NONE", "dims": list(dims)}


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


def _decompress(body: bytes, encoding: str, limit: int) -> bytes:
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


def _input_array(model: _Model, request: dict, tail: bytes, binary_expected: bool) -> np.ndarray:
    """The request's one input tensor, checked against the model's manifest entry."""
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
    tensor = inputs[0]
    where = f"input {want.name!r}"
    datatype, shape = tensor.get("datatype"), tensor.get("shape")
    if datatype != _DATATYPES[want.dtype]:
        raise HTTPError(400, f"{model.name}: {where} must have datatype {_DATATYPES[want.dtype]}, got {datatype!r}")
    if not isinstance(shape, list) or not all(_is_int(d) and d >= 0 for d in shape):
        raise HTTPError(400, f"{where}: 'shape' must be a list of non-negative integers, got {shape!r}")
    if len(shape) != 4 or shape[1:] != want.shape[1:] or not (
            1 <= shape[0] <= MAX_BATCH if want.shape[0] == -1 else shape[0] == want.shape[0]):
        batch = f"1..{MAX_BATCH}" if want.shape[0] == -1 else str(want.shape[0])
        dims = ", ".join(map(str, want.shape[1:]))
        raise HTTPError(400, f"{model.name}: {where} must have shape [{batch}, {dims}], got {shape}")
    params = _parameters(tensor, where)
    if "shared_memory_region" in params:
        raise HTTPError(400, f"{where}: shared memory is not supported by this server")
    dtype = np.dtype(want.dtype)
    count = math.prod(shape)
    if "binary_data_size" in params:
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
    chosen = []
    for t in outputs:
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
        chosen.append((name, binary))
    return chosen


# -- the HTTP handler ------------------------------------------------------------------------------

class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive: tritonclient keeps its connections open
    server_version = f"stamp/{__version__}"
    server: _HTTPServer

    # -- plumbing --------------------------------------------------------------------------------
    def version_string(self) -> str:
        return self.server_version

    def setup(self) -> None:
        super().setup()
        self.server.track(self.connection, True)

    def finish(self) -> None:
        try:
            super().finish()
        finally:
            self.server.track(self.connection, False)

    def log_message(self, format: str, *args: Any) -> None:
        if self.server.app.log_requests:
            log.info("%s %s", self.address_string(), format % args)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """Errors raised by the base class itself (bad request line or headers, unknown method): KServe JSON."""
        self.close_connection = True
        self._send_json(code, {"error": message or self.responses.get(code, ("error",))[0]})

    def _send(self, status: int, body: bytes = b"", content_type: str = "application/json",
              headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        if body or status != 200:
            self.send_header("Content-Type", content_type)
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.send_header("Content-Length", str(len(body)))
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _send_json(self, status: int, obj: Any, headers: dict[str, str] | None = None) -> None:
        self._send(status, json.dumps(obj, separators=(",", ":")).encode(), headers=headers)

    def _read_body(self) -> bytes:
        """The request body, refused (413) from Content-Length before a byte of it is read."""
        if self.headers.get("Transfer-Encoding", "identity").lower() != "identity":
            raise HTTPError(411, "chunked request bodies are not supported: send a Content-Length", close=True)
        raw = self.headers.get("Content-Length")
        if raw is None:
            return b""  # HTTP/1.1: no Content-Length and no Transfer-Encoding means no body
        if not raw.strip().isdigit():
            raise HTTPError(400, f"Content-Length {raw!r} is not a non-negative integer", close=True)
        n, limit = int(raw), self.server.app.max_body_bytes
        if n > limit:
            raise HTTPError(413, f"request body of {n} bytes is over the {limit} byte limit", close=True)
        self.connection.settimeout(self.server.app.body_timeout)  # a stalled body does not hold a thread forever
        try:
            body = self.rfile.read(n)
        except TimeoutError:
            raise HTTPError(408, f"request body not received within {self.server.app.body_timeout} s", close=True) from None
        finally:
            self.connection.settimeout(None)  # idle keep-alive connections may wait for their next request
        if len(body) != n:
            raise HTTPError(400, f"request body ended after {len(body)} of {n} bytes", close=True)
        encoding = self.headers.get("Content-Encoding", "").strip().lower()
        return _decompress(body, encoding, limit)

    def _linger(self, seconds: float = 2.0) -> None:
        """Half-close, then discard what the client is still sending for a moment.

        Closing a socket with unread request bytes makes the kernel send a reset,
        which can destroy the error response before the client reads it (a 413
        must reach a client that is still uploading).
        """
        try:
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + seconds
            while (left := deadline - time.monotonic()) > 0:
                self.connection.settimeout(left)
                if not self.connection.recv(1 << 16):
                    break
        except OSError:
            pass

    def _handle(self, method: str) -> None:
        try:
            body = self._read_body()
            status, payload, headers = self.server.app.dispatch(method, self.path, self.headers, body)
            if isinstance(payload, bytes):
                self._send(status, payload, headers.pop("Content-Type", "application/json"), headers)
            else:
                self._send_json(status, payload, headers)
        except HTTPError as exc:
            if exc.close:
                self.close_connection = True
            self._send_json(exc.status, {"error": exc.message})
            if exc.close:
                self._linger()
        except (ConnectionError, TimeoutError):
            self.close_connection = True  # the client went away: nothing to answer
        except Exception as exc:  # noqa: BLE001 (a bug must not take the connection's thread down unanswered)
            log.error("%s %s failed:\n%s", method, self.path, traceback.format_exc())
            self.close_connection = True
            try:
                self._send_json(500, {"error": f"internal server error: {type(exc).__name__}: {exc}"})
            except OSError:
                pass

    def do_GET(self) -> None:  # BaseHTTPRequestHandler's naming
        self._handle("GET")

    def do_POST(self) -> None:
        self._handle("POST")

    def do_HEAD(self) -> None:
        self._handle("HEAD")


class _HTTPServer(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, app: StampServer):
        self.app = app
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        super().__init__(address, _Handler)

    def track(self, conn: socket.socket, open_: bool) -> None:
        with self._connections_lock:
            (self._connections.add if open_ else self._connections.discard)(conn)

    def close_connections(self) -> None:
        """End every open (keep-alive) connection, so that no handler thread outlives the server."""
        with self._connections_lock:
            conns = list(self._connections)
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def handle_error(self, request, client_address) -> None:
        log.debug("connection from %s ended with an error:\n%s", client_address, traceback.format_exc())


# -- the server ------------------------------------------------------------------------------------

class StampServer:
    """Serve an :class:`Engine`'s packs over the KServe v2 / Triton HTTP API.

    ``port=0`` picks a free port (see :attr:`port`). Use :meth:`serve_forever`
    in the calling thread, or :meth:`start` for a background thread; stop with
    :meth:`shutdown` (or use the server as a context manager, which starts it).
    ``max_body_bytes`` bounds a request body (compressed and decompressed);
    ``body_timeout`` bounds the wait for a body once its headers have arrived.
    Each connection has its own thread; idle keep-alive connections stay open
    until the client closes them or the server shuts down (which closes them).
    Access logging goes to the ``stamp_deploy.runtime.server`` logger at INFO
    level when ``log_requests`` is true; unexpected errors are logged at ERROR.
    """

    def __init__(self, engine: Engine, host: str = "127.0.0.1", port: int = 8000,
                 max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, body_timeout: float = 30.0, log_requests: bool = False):
        if max_body_bytes < 1:
            raise ValueError(f"max_body_bytes must be positive, got {max_body_bytes}")
        self.engine = engine
        self.repository = Repository(engine)
        self.max_body_bytes = int(max_body_bytes)
        self.body_timeout = float(body_timeout)
        self.log_requests = log_requests
        self._httpd = _HTTPServer((host, port), self)
        self._thread: threading.Thread | None = None
        self._serving = False
        self._closed = False
        self._lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------------
    @property
    def host(self) -> str:
        return self._httpd.server_address[0]

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def serve_forever(self, poll_interval: float = 0.5) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("this server has been shut down")
            self._serving = True
        self._httpd.serve_forever(poll_interval)

    def start(self) -> StampServer:
        """Serve in a background (daemon) thread; returns self."""
        with self._lock:
            if self._thread is not None:
                return self
            self._thread = threading.Thread(target=self.serve_forever, name=f"stamp-server:{self.port}", daemon=True)
        self._thread.start()
        return self

    def shutdown(self) -> None:
        """Stop serving and close the listening socket (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            serving = self._serving
        if serving:
            self._httpd.shutdown()  # returns once serve_forever has left its loop
        self._httpd.server_close()
        self._httpd.close_connections()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> StampServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # -- routing ---------------------------------------------------------------------------------
    def dispatch(self, method: str, target: str, headers, body: bytes) -> tuple[int, Any, dict[str, str]]:
        """(status, JSON object or bytes, extra headers) for one request; refusals raise :class:`HTTPError`."""
        path = urlsplit(target).path
        parts = [unquote(p) for p in path.strip("/").split("/")]
        if not parts or parts[0] != "v2":
            raise HTTPError(404, f"unknown endpoint {path!r}")
        rest = parts[1:]

        def expect(*methods: str) -> None:
            allowed = set(methods) | ({"HEAD"} if "GET" in methods else set())
            if method not in allowed:
                raise HTTPError(405, f"{path} accepts {' and '.join(methods)}, not {method}")

        if not rest or rest == [""]:
            expect("GET")
            return 200, {"name": "stamp", "version": __version__, "extensions": EXTENSIONS}, {}
        if rest[0] == "health" and len(rest) == 2 and rest[1] in ("live", "ready"):
            expect("GET")
            return 200, b"", {}
        if rest[0] == "repository":
            expect("POST")
            if rest[1:] == ["index"]:
                ready_only = False
                if body.strip():
                    req = _parse_json(body, "repository index request")
                    if not isinstance(req, dict):
                        raise HTTPError(400, "the repository index request must be a JSON object")
                    ready_only = bool(req.get("ready", False))
                return 200, self.repository.index(ready_only), {}
            if len(rest) == 4 and rest[1] == "models" and rest[3] in ("load", "unload"):
                if body.strip():
                    req = _parse_json(body, f"repository {rest[3]} request")
                    if not isinstance(req, dict):
                        raise HTTPError(400, f"the repository {rest[3]} request must be a JSON object")
                    params = _parameters(req, f"{rest[3]} request")
                    if rest[3] == "load" and any(k == "config" or k.startswith("file:") for k in params):
                        raise HTTPError(400, "loading with an override config or files is not supported: "
                                             "packs load from their folder")
                (self.repository.load if rest[3] == "load" else self.repository.unload)(rest[2])
                return 200, b"", {}
            raise HTTPError(404, f"unknown endpoint {path!r}")
        if rest[0] == "models" and len(rest) >= 2:
            name, tail = rest[1], rest[2:]
            if tail[:1] == ["versions"]:
                if len(tail) < 2:
                    raise HTTPError(404, f"unknown endpoint {path!r}")
                if tail[1] != VERSION:
                    self._model(name)  # an unknown model is reported as such first
                    raise HTTPError(404, f"model {name!r} has no version {tail[1]!r} (versions: {VERSION})")
                tail = tail[2:]
            if not tail:
                expect("GET")
                return 200, self._metadata(self._model(name)), {}
            if tail == ["ready"]:
                expect("GET")
                self._model(name)
                return 200, b"", {}
            if tail == ["config"]:
                expect("GET")
                return 200, self._config(self._model(name)), {}
            if tail == ["infer"]:
                expect("POST")
                return self._infer(self._model(name), headers, body)
        raise HTTPError(404, f"unknown endpoint {path!r}")

    # -- models ----------------------------------------------------------------------------------
    def _model(self, name: str) -> _Model:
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

    @staticmethod
    def _metadata(model: _Model) -> dict:
        return {"name": model.name, "versions": [VERSION], "platform": "onnxruntime_onnx",
                "inputs": [_tensor_metadata(model.input)], "outputs": [_tensor_metadata(model.output)]}

    @staticmethod
    def _config(model: _Model) -> dict:
        batched = model.input.shape[0] == -1
        return {"name": model.name, "platform": "onnxruntime_onnx", "backend": "onnxruntime",
                "max_batch_size": MAX_BATCH if batched else 0,
                "input": [_tensor_config(model.input)], "output": [_tensor_config(model.output)],
                "instance_group": [{"name": model.name, "kind": "KIND_CPU", "count": 1}],
                "version_policy": {"latest": {"num_versions": 1}}}

    def _infer(self, model: _Model, headers, body: bytes) -> tuple[int, Any, dict[str, str]]:
        header_length = headers.get(HEADER_LENGTH)
        request, tail = _infer_request(body, header_length)
        outputs = _requested_outputs(model, request)
        x = _input_array(model, request, tail, binary_expected=header_length is not None)
        try:
            y = self.engine.run(model.pack, model.role, x)
        except EngineError as exc:  # wrong values (NaN) or shape, or the pack was unloaded meanwhile
            raise HTTPError(400, str(exc)) from None
        y = np.ascontiguousarray(y, dtype=y.dtype.newbyteorder("<"))
        datatype = _DATATYPES.get(np.dtype(y.dtype).newbyteorder("=").name)
        if datatype is None:
            raise RuntimeError(f"{model.name}: the model returned {y.dtype}, which this server cannot send")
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
            return 200, head, {"Content-Type": "application/json"}
        return 200, b"".join([head, *blobs]), {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(head))}
