"""gRPC v2 (``inference.GRPCInferenceService``): KServe's servicer, completed for Triton's clients, on a chosen address.

``kserve.protocol.grpc.server.GRPCServer`` listens on ``[::]`` and does not
report the port it bound; this binds ``host:port`` (0: a free port, see
:attr:`GRPCEndpoint.port`) with KServe's exception-to-status interceptor
(``InvalidInput``: ``INVALID_ARGUMENT``, ``ModelNotFound``: ``NOT_FOUND``,
``ModelNotReady``: ``UNAVAILABLE``) and :class:`StampServicer`, a subclass of
KServe's ``InferenceServicer`` that answers what a stock ``tritonclient.grpc``
client asks and KServe's does not:

- ``RepositoryIndex`` (KServe's proto has none): the REST index's models, in
  Triton's messages (:mod:`stamp_deploy.serve.triton_messages`);
- ``RepositoryModelLoad`` / ``RepositoryModelUnload`` in Triton's layout
  (model name in field 2; KServe's proto has it in field 1, so a Triton client's
  name never reached KServe's servicer), reading field 1 as the model name when
  field 2 is empty, as a client of KServe's proto sends it;
- ``ModelConfig`` and ``ModelStatistics`` answered ``UNIMPLEMENTED`` with what to
  use instead (gRPC's own answer to an unknown method says only "Method not found");
- ``ModelInfer`` checks every input's datatype and shape by the rules of
  :mod:`stamp_deploy.runtime.oip` before KServe decodes it, so a malformed input
  is ``INVALID_ARGUMENT`` naming the input.

The method table is built from the two service descriptors (KServe's, then
this server's, whose methods replace KServe's of the same name) and added as
one generic handler, in place of KServe's generated
``add_GRPCInferenceServiceServicer_to_server``, which would register KServe's
load and unload messages first.
"""

from __future__ import annotations

from concurrent import futures

import grpc
from google.protobuf import message_factory
from grpc import aio
from grpc_interceptor.exceptions import Unimplemented
from kserve.errors import InvalidInput
from kserve.protocol.dataplane import DataPlane
from kserve.protocol.grpc import grpc_predict_v2_pb2
from kserve.protocol.grpc.interceptors import ExceptionToStatusInterceptor
from kserve.protocol.grpc.servicer import InferenceServicer
from kserve.protocol.model_repository_extension import ModelRepositoryExtension

from ..runtime.oip import ProtocolError, check_tensor
from .triton_messages import METHODS, SERVICE, message

__all__ = ["UNSERVED", "GRPCEndpoint", "StampServicer"]

# Triton methods a stock client calls that a KServe ModelServer does not serve: what each is, and what to use instead
UNSERVED = {
    "ModelConfig": "model configuration (Triton's config.pbtxt) is not served by this KServe server: "
    "ModelMetadata gives the inputs and outputs",
    "ModelStatistics": "inference statistics are not served by this KServe server: scrape /metrics (Prometheus) "
    "on the REST port instead",
}


def _model_name(request, verb: str) -> str:
    """The model a load or unload request names: Triton's ``model_name`` (field 2) or, when that is empty,
    field 1 (KServe's ``model_name``; Triton's ``repository_name``, which names no repository here)."""
    if request.model_name and request.repository_name:
        raise InvalidInput(
            f"{verb} {request.model_name!r}: repository_name {request.repository_name!r} is not "
            "served: this server has one unnamed repository, leave repository_name empty"
        )
    name = request.model_name or request.repository_name
    if not name:
        raise InvalidInput(f"{verb}: the request names no model (model_name is empty)")
    return name


class StampServicer(InferenceServicer):
    """KServe's ``InferenceServicer`` with Triton's repository methods and input checks (see the module)."""

    def __init__(self, data_plane: DataPlane, repository: ModelRepositoryExtension):
        super().__init__(data_plane, repository)
        self.repository = repository

    async def ModelInfer(self, request, context):
        for tensor in request.inputs:
            try:
                check_tensor(tensor.name, tensor.datatype, list(tensor.shape), tensor.parameters)
            except ProtocolError as exc:
                raise InvalidInput(f"{request.model_name}: {exc}") from None
        return await super().ModelInfer(request, context)

    async def RepositoryIndex(self, request, context):
        """Every model with its state, as ``POST /v2/repository/index`` lists them (``ready``: the ready ones)."""
        if request.repository_name:
            raise InvalidInput(
                f"repository_name {request.repository_name!r} is not served: this server has one "
                "unnamed repository, leave repository_name empty"
            )
        index = message("RepositoryIndexResponse")
        models = await self.repository.index(request.ready)
        return index(models=[index.ModelIndex(name=m["name"], state=m["state"], reason=m["reason"]) for m in models])

    async def RepositoryModelLoad(self, request, context):
        """(Re)load the pack a pack or model name names, from its folder; load parameters (a config or files to
        load instead) are refused: a pack is served as exported."""
        name = _model_name(request, "load")
        if request.parameters:
            raise InvalidInput(
                f"load {name!r}: parameters {', '.join(sorted(request.parameters))} are not "
                "supported: a pack is loaded as exported, from its folder"
            )
        await self.repository.load(name)
        return message("RepositoryModelLoadResponse")(model_name=name, isLoaded=True)

    async def RepositoryModelUnload(self, request, context):
        """Unload the pack a pack or model name names, both of its models (parameters such as Triton's
        ``unload_dependents`` change nothing: a pack has no dependents)."""
        name = _model_name(request, "unload")
        await self.repository.unload(name)
        return message("RepositoryModelUnloadResponse")(model_name=name, isUnloaded=True)

    async def ModelConfig(self, request, context):
        raise Unimplemented(UNSERVED["ModelConfig"])

    async def ModelStatistics(self, request, context):
        raise Unimplemented(UNSERVED["ModelStatistics"])


def _handlers(servicer: StampServicer) -> dict[str, grpc.RpcMethodHandler]:
    """Every unary method of KServe's service, then of this server's (which replace KServe's of the same name)."""
    kserve = grpc_predict_v2_pb2.DESCRIPTOR.services_by_name[SERVICE.rpartition(".")[2]].methods
    table = {}
    for method in (*kserve, *METHODS):
        request, response = (message_factory.GetMessageClass(t) for t in (method.input_type, method.output_type))
        table[method.name] = grpc.unary_unary_rpc_method_handler(
            getattr(servicer, method.name),
            request_deserializer=request.FromString,
            response_serializer=response.SerializeToString,
        )
    return table


class GRPCEndpoint:
    """The gRPC server of one StampServer; :meth:`start` and :meth:`stop` run in its event loop."""

    def __init__(
        self,
        data_plane: DataPlane,
        repository: ModelRepositoryExtension,
        host: str,
        port: int,
        max_message_bytes: int,
        max_threads: int,
        grace_period: float,
    ):
        self.data_plane, self.repository = data_plane, repository
        self.host, self.port = host, port
        self.max_message_bytes, self.max_threads, self.grace_period = max_message_bytes, max_threads, grace_period
        self._server: aio.Server | None = None

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    async def start(self) -> None:
        """Bind and start serving; ``port`` is then the bound port. OSError when the address cannot be bound."""
        server = aio.server(
            futures.ThreadPoolExecutor(max_workers=self.max_threads),
            interceptors=(ExceptionToStatusInterceptor(),),
            options=[
                ("grpc.max_send_message_length", -1),  # answers are bounded by the models
                ("grpc.max_receive_message_length", self.max_message_bytes),
            ],
        )
        servicer = StampServicer(self.data_plane, self.repository)
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, _handlers(servicer)),))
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
