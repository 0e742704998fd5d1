"""KServe's data plane with stamp's REST request decoding (the binary tensor data extension, checked).

KServe's own decoding turns binary tensors into Python lists and answers some
malformed bodies with a 500; here a REST body is split and every input decoded
by :mod:`stamp_deploy.runtime.oip` (raw little-endian bytes stay numpy arrays,
every size is checked), so a bad request is a 400 naming what is wrong. gRPC
inputs are checked by :class:`~stamp_deploy.serve.rpc.StampServicer` (datatype,
shape) before KServe decodes them (``InferRequest.from_grpc``), then by the model
(:mod:`stamp_deploy.serve.models`).
"""

from __future__ import annotations

from kserve import InferInput, InferRequest
from kserve.errors import InvalidInput
from kserve.protocol.dataplane import DataPlane
from kserve.protocol.infer_type import RequestedOutput
from kserve.protocol.rest.v2_datamodels import InferenceRequest

from ..runtime.oip import HEADER_LENGTH, ProtocolError, check_binary_flag, request_tensors, split_body

__all__ = ["StampDataPlane"]


def _requested_outputs(request: dict) -> list[RequestedOutput] | None:
    outputs = request.get("outputs")
    if outputs is None or outputs == []:
        return None
    if not isinstance(outputs, list) or not all(
        isinstance(o, dict) and isinstance(o.get("name"), str) for o in outputs
    ):
        raise ProtocolError("'outputs' must be a list of objects with a 'name'")
    for o in outputs:
        if not isinstance(o.get("parameters") or {}, dict):
            raise ProtocolError(f"output {o['name']!r}: 'parameters' must be a JSON object")
        check_binary_flag(f"output {o['name']!r}", o.get("parameters") or {}, "binary_data")
    return [RequestedOutput(o["name"], o.get("parameters") or {}) for o in outputs]


def _infer_request(request: dict, tail: bytes, binary: bool, model_name: str) -> InferRequest:
    """A KServe InferRequest of numpy inputs from a parsed REST request."""
    params = request.get("parameters")
    if params is not None and not isinstance(params, dict):
        raise ProtocolError("request: 'parameters' must be a JSON object")
    check_binary_flag("request", params or {}, "binary_data_output")
    inputs = [InferInput(t.name, t.shape, t.datatype, data=t.array) for t in request_tensors(request, tail, binary)]
    request_id = request.get("id")
    return InferRequest(
        model_name,
        inputs,
        request_id=None if request_id is None else str(request_id),
        parameters=params,
        request_outputs=_requested_outputs(request),
    )


class StampDataPlane(DataPlane):
    """DataPlane whose REST v2 decoding follows :mod:`stamp_deploy.runtime.oip`."""

    def decode_inference_request(self, body: bytes | InferenceRequest, headers: dict, model_name: str) -> InferRequest:
        try:
            if isinstance(body, bytes):
                header = headers.get(HEADER_LENGTH.lower())
                request, tail = split_body(body, header)
                return _infer_request(request, tail, header is not None, model_name)
            return _infer_request(body.model_dump(exclude_none=True), b"", False, model_name)
        except ProtocolError as exc:
            raise InvalidInput(str(exc)) from None
