"""KServe's REST endpoints (v2, metrics) on an app of this server's own, on a socket bound by the caller.

``kserve.protocol.rest.server.RESTServer`` adds its endpoints to the one
application of ``kserve.model_server`` and listens on ``0.0.0.0``; here every
server gets a fresh FastAPI application (several servers in one process each
answer for their own engine) and uvicorn serves the socket
:class:`~stamp_deploy.serve.server.StampServer` bound on its host and port.
Added to KServe's routes: ``POST /v2/repository/index`` (the repository
extension's index, which KServe's REST server does not route), a 501 naming
what to use instead for Triton's model configuration and statistics routes,
a check of the request head before the body is read (413 for a body over the
limit, decided from ``Content-Length``; 400 for more than one
``Inference-Header-Content-Length``), 400 instead of FastAPI's 422 for a body
it cannot parse, and KServe's error body ``{"error": ...}`` (what Triton's
clients decode) for every refusal, FastAPI's own (404, 405, a body it cannot
read) included.
"""

from __future__ import annotations

import json
from importlib import metadata

import uvicorn
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from kserve.protocol.dataplane import DataPlane
from kserve.protocol.model_repository_extension import ModelRepositoryExtension
from kserve.protocol.rest.server import RESTServer
from starlette.exceptions import HTTPException

from ..runtime.oip import HEADER_LENGTH

__all__ = ["UNSERVED", "StampRESTServer"]

# Triton routes a stock client calls that a KServe ModelServer does not serve: what each is, and what to use instead
UNSERVED = {
    "config": "model configuration (Triton's config.pbtxt) is not served by this KServe server: "
    "the model metadata (GET /v2/models/{model}) gives the inputs and outputs",
    "stats": "inference statistics are not served by this KServe server: scrape /metrics (Prometheus) instead",
}


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    details = "; ".join(f"{'.'.join(map(str, e.get('loc', ())))}: {e.get('msg')}" for e in exc.errors()[:5])
    return JSONResponse(status_code=400, content={"error": f"malformed request: {details}"})


async def _http_error(request: Request, exc: HTTPException) -> JSONResponse:
    """FastAPI's own refusals (no such route, a method not allowed, a body it cannot read) in KServe's error body."""
    return JSONResponse(
        status_code=exc.status_code,
        headers=getattr(exc, "headers", None),
        content={"error": f"{exc.detail}: {request.method} {request.url.path}"},
    )


def _unserved(what: str):
    async def answer() -> JSONResponse:
        return JSONResponse(status_code=501, content={"error": UNSERVED[what]})

    return answer


class _RequestHead:
    """ASGI middleware judging a request by its head, before its body is read: a body over ``limit`` bytes (413),
    without a Content-Length (411), or with more than one Inference-Header-Content-Length (400: which one holds
    is ambiguous, and the application sees only one)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            headers = dict(scope["headers"])
            length, chunked = (
                headers.get(b"content-length"),
                b"chunked" in headers.get(b"transfer-encoding", b"").lower(),
            )
            header_lengths = sum(1 for k, _ in scope["headers"] if k.lower() == _HEADER_LENGTH)
            error = None
            if header_lengths > 1:
                error = (400, f"{HEADER_LENGTH} given {header_lengths} times: give it once")
            elif chunked and length is None:
                error = (411, "chunked request bodies are not supported: send a Content-Length")
            elif length is not None and length.strip().isdigit() and int(length) > self.limit:
                error = (413, f"request body of {int(length)} bytes is over the {self.limit} byte limit")
            if error is not None:
                body = json.dumps({"error": error[1]}).encode()
                await send(
                    {
                        "type": "http.response.start",
                        "status": error[0],
                        "headers": [
                            (b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"),
                        ],
                    }
                )
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


_HEADER_LENGTH = HEADER_LENGTH.lower().encode()


class StampRESTServer(RESTServer):
    """KServe's RESTServer with its endpoints on a fresh app, served by uvicorn on ``host``."""

    def __init__(
        self,
        data_plane: DataPlane,
        repository: ModelRepositoryExtension,
        host: str,
        port: int,
        max_body_bytes: int,
        grace_period: int,
        log_requests: bool,
    ):
        super().__init__("kserve.model_server:app", data_plane, repository, port, grace_period=grace_period)
        self.max_body_bytes = max_body_bytes
        self.config.app = self.create_application()
        self.config.host = host
        self.config.access_log = log_requests
        self.server = uvicorn.Server(self.config)

    def create_application(self) -> FastAPI:
        """The application of this server: KServe's endpoints and error handlers, stamp's additions."""
        app = FastAPI(
            title="stamp serve (KServe ModelServer)", version=metadata.version("kserve"), docs_url=None, redoc_url=None
        )
        app.add_api_route("/v2/repository/index", self._index, methods=["POST"])
        for path, what in (
            ("/v2/models/stats", "stats"),
            ("/v2/models/{model_name}/stats", "stats"),
            ("/v2/models/{model_name}/config", "config"),
            ("/v2/models/{model_name}/versions/{model_version}/stats", "stats"),
            ("/v2/models/{model_name}/versions/{model_version}/config", "config"),
        ):
            app.add_api_route(path, _unserved(what), methods=["GET"])  # before KServe's /v2/models/{model_name}
        self._register_endpoints(app)
        self._add_exception_handlers(app)
        app.add_exception_handler(RequestValidationError, _validation_error)
        app.add_exception_handler(HTTPException, _http_error)
        app.add_middleware(_RequestHead, limit=self.max_body_bytes)
        return app

    async def _index(self, request: Request) -> JSONResponse:
        """Every model with its state (``{"ready": true}``: the ready ones only)."""
        body = await request.body()
        try:
            req = json.loads(body) if body.strip() else {}
        except ValueError as exc:
            return JSONResponse(status_code=400, content={"error": f"malformed repository index request: {exc}"})
        if not isinstance(req, dict) or not isinstance(req.get("ready", False), bool):
            return JSONResponse(status_code=400, content={"error": 'the index request must be {"ready": true|false}'})
        return JSONResponse(await self.model_repository_extension.index(req.get("ready", False)))

    async def serve(self, sockets) -> None:
        await self.server.serve(sockets=sockets)

    def stop_serving(self) -> None:
        self.server.should_exit = True
