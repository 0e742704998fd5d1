"""KServe's REST endpoints (v2, metrics) on an app of this server's own, on a socket bound by the caller.

``kserve.protocol.rest.server.RESTServer`` adds its endpoints to the one
application of ``kserve.model_server`` and listens on ``0.0.0.0``; here every
server gets a fresh FastAPI application (several servers in one process each
answer for their own engine) and uvicorn serves the socket
:class:`~stamp_deploy.serve.server.StampServer` bound on its host and port.
Added to KServe's routes: ``POST /v2/repository/index`` (the repository
extension's index, which KServe's REST server does not route), a body-size
limit (413, decided from ``Content-Length`` before the body is read) and 400
instead of FastAPI's 422 for a body it cannot parse.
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

__all__ = ["StampRESTServer"]


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    details = "; ".join(f"{'.'.join(map(str, e.get('loc', ())))}: {e.get('msg')}" for e in exc.errors()[:5])
    return JSONResponse(status_code=400, content={"error": f"malformed request: {details}"})


class _BodyLimit:
    """ASGI middleware: refuse a body over ``limit`` bytes (413) or without a Content-Length (411)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            headers = dict(scope["headers"])
            length, chunked = headers.get(b"content-length"), b"chunked" in headers.get(b"transfer-encoding", b"").lower()
            error = None
            if chunked and length is None:
                error = (411, "chunked request bodies are not supported: send a Content-Length")
            elif length is not None and length.strip().isdigit() and int(length) > self.limit:
                error = (413, f"request body of {int(length)} bytes is over the {self.limit} byte limit")
            if error is not None:
                body = json.dumps({"error": error[1]}).encode()
                await send({"type": "http.response.start", "status": error[0],
                            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                        (b"connection", b"close")]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


class StampRESTServer(RESTServer):
    """KServe's RESTServer with its endpoints on a fresh app, served by uvicorn on ``host``."""

    def __init__(self, data_plane: DataPlane, repository: ModelRepositoryExtension, host: str, port: int,
                 max_body_bytes: int, grace_period: int, log_requests: bool):
        super().__init__("kserve.model_server:app", data_plane, repository, port, grace_period=grace_period)
        self.max_body_bytes = max_body_bytes
        self.config.app = self.create_application()
        self.config.host = host
        self.config.access_log = log_requests
        self.server = uvicorn.Server(self.config)

    def create_application(self) -> FastAPI:
        """The application of this server: KServe's endpoints and error handlers, stamp's additions."""
        app = FastAPI(title="stamp serve (KServe ModelServer)", version=metadata.version("kserve"), docs_url=None,
                      redoc_url=None)
        app.add_api_route("/v2/repository/index", self._index, methods=["POST"])
        self._register_endpoints(app)
        self._add_exception_handlers(app)
        app.add_exception_handler(RequestValidationError, _validation_error)
        app.add_middleware(_BodyLimit, limit=self.max_body_bytes)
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
