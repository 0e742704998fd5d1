"""KServe's gRPC v2 servicer (``inference.GRPCInferenceService``, what Triton's clients speak) on a chosen address.

``kserve.protocol.grpc.server.GRPCServer`` listens on ``[::]`` and does not
report the port it bound; this binds ``host:port`` (0: a free port, see
:attr:`GRPCEndpoint.port`) with KServe's servicer and its exception-to-status
interceptor (``InvalidInput``: ``INVALID_ARGUMENT``, ``ModelNotFound``:
``NOT_FOUND``, ``ModelNotReady``: ``UNAVAILABLE``).
"""

from __future__ import annotations

from concurrent import futures

from grpc import aio
from kserve.protocol.dataplane import DataPlane
from kserve.protocol.grpc import grpc_predict_v2_pb2_grpc
from kserve.protocol.grpc.interceptors import ExceptionToStatusInterceptor
from kserve.protocol.grpc.servicer import InferenceServicer
from kserve.protocol.model_repository_extension import ModelRepositoryExtension

__all__ = ["GRPCEndpoint"]


class GRPCEndpoint:
    """The gRPC server of one StampServer; :meth:`start` and :meth:`stop` run in its event loop."""

    def __init__(self, data_plane: DataPlane, repository: ModelRepositoryExtension, host: str, port: int,
                 max_message_bytes: int, max_threads: int, grace_period: float):
        self.data_plane, self.repository = data_plane, repository
        self.host, self.port = host, port
        self.max_message_bytes, self.max_threads, self.grace_period = max_message_bytes, max_threads, grace_period
        self._server: aio.Server | None = None

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    async def start(self) -> None:
        """Bind and start serving; ``port`` is then the bound port. OSError when the address cannot be bound."""
        server = aio.server(futures.ThreadPoolExecutor(max_workers=self.max_threads),
                            interceptors=(ExceptionToStatusInterceptor(),),
                            options=[("grpc.max_send_message_length", -1),  # answers are bounded by the models
                                     ("grpc.max_receive_message_length", self.max_message_bytes)])
        grpc_predict_v2_pb2_grpc.add_GRPCInferenceServiceServicer_to_server(
            InferenceServicer(self.data_plane, self.repository), server)
        try:
            bound = server.add_insecure_port(self.address)
        except RuntimeError as exc:  # grpc raises RuntimeError when it cannot bind
            raise OSError(f"cannot listen on {self.address} (gRPC): {exc}") from None
        if bound == 0:
            raise OSError(f"cannot listen on {self.address} (gRPC)")
        self.port = bound
        await server.start()
        self._server = server

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.stop(grace=self.grace_period)
            self._server = None
