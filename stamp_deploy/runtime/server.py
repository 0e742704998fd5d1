"""The HTTP transport of the inference server for loaded packs (KServe v2 REST API, no torch).

A stock ``tritonclient.http.InferenceServerClient`` (or any KServe v2 client)
works against it unchanged. Standard library, numpy and the torch-free runtime
only: :class:`http.server.ThreadingHTTPServer`, HTTP/1.1 with keep-alive, one
thread per connection, every response with a ``Content-Length``. This module
reads bodies, routes ``/v2/...`` paths and writes responses; what a request
means is decided by :mod:`stamp_deploy.runtime.oip`. The endpoints, the binary
tensor data extension and the request rules are described in
``docs/formats/serving.md``.
"""

from __future__ import annotations

import http.server
import json
import logging
import socket
import threading
import time
import traceback
from typing import Any
from urllib.parse import unquote, urlsplit

from ..version import __version__
from .engine import Engine
from .oip import HEADER_LENGTH, ROLES, HTTPError, InferenceProtocol, Repository, decompress, model_names

__all__ = ["DEFAULT_MAX_BODY_BYTES", "ROLES", "HTTPError", "Repository", "StampServer", "model_names"]

log = logging.getLogger(__name__)

DEFAULT_MAX_BODY_BYTES = 64 << 20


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
        return decompress(body, encoding, limit)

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
        self.protocol = InferenceProtocol(engine, self.repository)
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
        if not rest or rest == [""]:
            _expect(method, path, "GET")
            return 200, self.protocol.server_metadata(), {}
        if rest[0] == "health" and len(rest) == 2 and rest[1] in ("live", "ready"):
            _expect(method, path, "GET")
            return 200, b"", {}
        if rest[0] == "repository":
            _expect(method, path, "POST")
            return self._repository_route(path, rest[1:], body)
        if rest[0] == "models" and len(rest) >= 2:
            return self._model_route(method, path, rest[1], rest[2:], headers, body)
        raise HTTPError(404, f"unknown endpoint {path!r}")

    def _repository_route(self, path: str, rest: list[str], body: bytes) -> tuple[int, Any, dict[str, str]]:
        """``/v2/repository/index`` and ``/v2/repository/models/{name}/(load|unload)``."""
        if rest == ["index"]:
            return 200, self.protocol.repository_index(body), {}
        if len(rest) == 3 and rest[0] == "models" and rest[2] in ("load", "unload"):
            self.protocol.repository_action(rest[2], rest[1], body)
            return 200, b"", {}
        raise HTTPError(404, f"unknown endpoint {path!r}")

    def _model_route(self, method: str, path: str, name: str, tail: list[str], headers,
                     body: bytes) -> tuple[int, Any, dict[str, str]]:
        """``/v2/models/{name}[/versions/1][/ready|/config|/infer]``."""
        if tail[:1] == ["versions"]:
            if len(tail) < 2:
                raise HTTPError(404, f"unknown endpoint {path!r}")
            self.protocol.check_version(name, tail[1])
            tail = tail[2:]
        if not tail:
            _expect(method, path, "GET")
            return 200, self.protocol.metadata(name), {}
        if tail == ["ready"]:
            _expect(method, path, "GET")
            self.protocol.model(name)
            return 200, b"", {}
        if tail == ["config"]:
            _expect(method, path, "GET")
            return 200, self.protocol.config(name), {}
        if tail == ["infer"]:
            _expect(method, path, "POST")
            payload, response_headers = self.protocol.infer(name, headers.get(HEADER_LENGTH), body)
            return 200, payload, response_headers
        raise HTTPError(404, f"unknown endpoint {path!r}")


def _expect(method: str, path: str, *methods: str) -> None:
    """Refuse (405) a method the endpoint does not accept; HEAD goes wherever GET does."""
    allowed = set(methods) | ({"HEAD"} if "GET" in methods else set())
    if method not in allowed:
        raise HTTPError(405, f"{path} accepts {' and '.join(methods)}, not {method}")
