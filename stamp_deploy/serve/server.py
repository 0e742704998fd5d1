""":class:`StampServer`: KServe's ModelServer serving an engine's packs over REST and gRPC v2.

A subclass of ``kserve.ModelServer``: its model repository holds each pack's
two models (:mod:`stamp_deploy.serve.repository`), its data plane decodes REST
requests by stamp's rules (:mod:`stamp_deploy.serve.dataplane`), and it serves
KServe's REST endpoints (v2, ``/metrics``) and gRPC servicer. Unlike
``ModelServer.start``, which binds every interface, installs signal handlers
and blocks, the REST socket is bound when the server is made (``http_port=0``:
a free port, see :attr:`StampServer.http_port`), and :meth:`StampServer.start`
serves REST and gRPC in one event loop in a background thread;
:meth:`StampServer.serve_forever` waits on it.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import threading
from concurrent.futures import ThreadPoolExecutor

from kserve import ModelServer
from kserve.errors import InvalidInput, ModelNotFound, ModelNotReady

from ..runtime.engine import Engine
from .dataplane import StampDataPlane
from .repository import PackRepository, RepositoryExtension
from .rest import StampRESTServer
from .rpc import GRPCEndpoint

__all__ = ["DEFAULT_MAX_BODY_BYTES", "StampServer"]

DEFAULT_MAX_BODY_BYTES = 64 << 20


class _ClientErrors(logging.Filter):
    """Drop KServe's ERROR records (with tracebacks) for requests refused as the client's fault."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, (InvalidInput, ModelNotFound, ModelNotReady))


def _quiet(log_requests: bool) -> None:
    """KServe logs every call at INFO and every refused request as an ERROR; unless requests are to be logged,
    keep warnings and the errors that are the server's."""
    level = logging.INFO if log_requests else logging.WARNING
    for name in ("kserve", "kserve.trace", "uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).setLevel(level)
    kserve_log = logging.getLogger("kserve")
    if not log_requests and not any(isinstance(f, _ClientErrors) for f in kserve_log.filters):
        kserve_log.addFilter(_ClientErrors())


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        return socket.create_server((host, port), family=family, backlog=128)
    except OSError as exc:
        raise OSError(f"cannot listen on {host}:{port} (REST): {exc.strerror or exc}") from None


class StampServer(ModelServer):
    """Serve ``engine``'s packs as ``<pack>.adapter`` and ``<pack>.reverter`` over KServe v2 REST and gRPC.

    ``http_port``/``grpc_port`` 0 pick free ports; ``grpc_port=None`` serves
    REST only. ``max_body_bytes`` bounds a REST body and a received gRPC message.
    ``threads``: the event loop's pool that runs the engine (and so the most
    inferences at once). Use as a context manager (starts, then shuts down) or
    call :meth:`start` and :meth:`shutdown`.
    """

    def __init__(
        self,
        engine: Engine,
        host: str = "127.0.0.1",
        http_port: int = 8080,
        grpc_port: int | None = 8081,
        max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
        threads: int | None = None,
        log_requests: bool = False,
        grace_period: int = 5,
    ):
        if max_body_bytes < 1:
            raise ValueError(f"max_body_bytes must be positive, got {max_body_bytes}")
        repository = PackRepository(engine)
        super().__init__(
            http_port=http_port,
            grpc_port=grpc_port or 0,
            registered_models=repository,
            enable_grpc=grpc_port is not None,
            enable_latency_logging=log_requests,
            grace_period=grace_period,
            max_asyncio_workers=threads or min(32, (os.cpu_count() or 1) + 4),
        )
        _quiet(log_requests)
        self.engine, self.host = engine, host
        self.dataplane = StampDataPlane(model_registry=repository)
        self.model_repository_extension = RepositoryExtension(repository)
        self._socket = _bind(host, http_port)
        self.http_port = self._socket.getsockname()[1]
        self.rest = StampRESTServer(
            self.dataplane,
            self.model_repository_extension,
            host,
            self.http_port,
            max_body_bytes,
            grace_period,
            log_requests,
        )
        self.grpc = (
            None
            if grpc_port is None
            else GRPCEndpoint(
                self.dataplane,
                self.model_repository_extension,
                host,
                grpc_port,
                max_body_bytes,
                self.max_threads,
                grace_period,
            )
        )
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._closed = False

    # -- addresses -------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The REST base URL, ``http://host:port``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.http_port}"

    @property
    def grpc_address(self) -> str | None:
        """``host:port`` of the gRPC server once started (None when serving REST only)."""
        return None if self.grpc is None else self.grpc.address

    # -- lifecycle -------------------------------------------------------------------------------
    async def _serve_all(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop.set_default_executor(
            ThreadPoolExecutor(max_workers=self.max_asyncio_workers, thread_name_prefix="stamp-serve")
        )
        if self.grpc is not None:
            await self.grpc.start()
        rest = asyncio.create_task(self.rest.serve([self._socket]))
        while not self.rest.server.started and not rest.done():
            await asyncio.sleep(0.01)
        self._started.set()
        try:
            await rest
        finally:
            if self.grpc is not None:
                await self.grpc.stop()

    def _run(self) -> None:
        try:
            asyncio.run(self._serve_all())
        except BaseException as exc:  # noqa: BLE001 (handed to the thread that waits for the start)
            self._error = exc
        finally:
            self._started.set()

    def start(self, models: list | None = None) -> StampServer:
        """Serve REST and gRPC in a background thread; returns once both listen (errors are raised here).

        ``models``: further KServe models to register besides the packs' (KServe's ``start`` takes them too)."""
        for model in models or []:
            self.register_model(model)
        if self._thread is None:
            if self._closed:
                raise RuntimeError("this server has been shut down")
            self._thread = threading.Thread(target=self._run, name=f"stamp-serve:{self.http_port}", daemon=True)
            self._thread.start()
        self._started.wait()
        if self._error is not None:
            raise self._error
        if not self._thread.is_alive():
            raise RuntimeError("the server stopped while starting")
        return self

    def serve_forever(self) -> None:
        """Start, then wait until :meth:`shutdown` (from another thread) or Ctrl-C (KeyboardInterrupt)."""
        self.start()
        while self._thread.is_alive():
            self._thread.join(0.5)

    def shutdown(self) -> None:
        """Stop serving (in-flight requests are answered first) and close the sockets; idempotent."""
        self._closed = True
        if self._thread is not None and self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.rest.stop_serving)
            self._thread.join()
        self._socket.close()

    def __enter__(self) -> StampServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.shutdown()
