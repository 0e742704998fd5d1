"""One role of one pack as a KServe model: metadata from the manifest, inference through ``Engine.run``.

The request's input is checked by the rules of :mod:`stamp_deploy.runtime.oip`
(name, datatype, shape) before anything runs; the engine then checks values
(NaN, infinite) as it does on the vehicle. Refusals are KServe's
``InvalidInput`` (REST 400, gRPC ``INVALID_ARGUMENT``); a model whose pack was
unloaded is ``ModelNotReady``. The engine runs in the event loop's thread pool,
so REST, gRPC and health requests are answered while a model runs.
"""

from __future__ import annotations

import asyncio

import numpy as np
from kserve import InferOutput, InferRequest, InferResponse, Model
from kserve.errors import InvalidInput, ModelNotReady
from kserve.utils.utils import generate_uuid

from ..pack.io import DTYPES
from ..runtime.engine import Engine, EngineError, ModelFailure
from ..runtime.oip import ProtocolError, check_input, check_outputs, tensor_metadata

__all__ = ["PackModel", "not_ready"]


def not_ready(name: str, detail: str) -> ModelNotReady:
    """KServe's ModelNotReady (REST 503, gRPC UNAVAILABLE) with the ``reason`` its gRPC interceptor reads."""
    exc = ModelNotReady(name, detail)
    exc.reason = str(exc)
    return exc


class PackModel(Model):
    """``<pack>.<role>`` of a pack loaded in ``engine``; ready while the engine holds the pack."""

    def __init__(self, engine: Engine, pack: str, role: str):
        super().__init__(f"{pack}.{role}")
        self.engine, self.pack, self.role = engine, pack, role
        entry = engine.pack(pack).entries[role]
        self.input, self.output = entry.input, entry.output
        self.ready = True

    def refresh(self) -> None:
        """Take the tensors of the pack as loaded now (a reloaded folder may hold another export)."""
        entry = self.engine.pack(self.pack).entries[self.role]
        self.input, self.output = entry.input, entry.output

    async def healthy(self) -> bool:
        self.ready = self.pack in self.engine.packs
        return self.ready

    def load(self) -> bool:
        """Never loads on its own (KServe's data plane asks before an inference): packs load through the repository."""
        return self.ready

    def get_input_types(self) -> list[dict]:
        return [tensor_metadata(self.input)]

    def get_output_types(self) -> list[dict]:
        return [tensor_metadata(self.output)]

    def _array(self, request: InferRequest) -> np.ndarray:
        """The request's one input as the manifest declares it, or InvalidInput saying what is wrong."""
        inputs = request.inputs
        try:
            check_outputs(self.name, self.output, [o.name for o in request.request_outputs or []])
            check_input(
                self.name,
                self.input,
                [t.name for t in inputs],
                inputs[0].datatype if inputs else "",
                list(inputs[0].shape) if inputs else [],
            )
        except ProtocolError as exc:
            raise InvalidInput(str(exc)) from None
        try:
            x = inputs[0].as_numpy()
        except ValueError as exc:  # raw gRPC bytes that do not fill the shape
            raise InvalidInput(
                f"{self.name}: input {self.input.name!r}: data does not match shape {list(inputs[0].shape)}: {exc}"
            ) from None
        return np.ascontiguousarray(x, dtype=DTYPES[self.input.dtype].numpy)

    async def predict(
        self, payload: InferRequest, headers: dict | None = None, response_headers: dict | None = None
    ) -> InferResponse:
        x = self._array(payload)
        if self.pack not in self.engine.packs:
            raise not_ready(
                self.name, f"its pack is unloaded; load it with POST /v2/repository/models/{self.name}/load"
            )
        try:
            y = await asyncio.get_running_loop().run_in_executor(None, self.engine.run, self.pack, self.role, x)
        except ModelFailure:  # onnxruntime failed on checked inputs: the server's fault (500), never the client's
            raise
        except EngineError as exc:  # NaN or infinite values, or the pack was unloaded meanwhile
            raise InvalidInput(str(exc)) from None
        out = InferOutput(self.output.name, list(y.shape), DTYPES[self.output.dtype].kserve)
        out.set_data_from_numpy(y, binary_data=True)  # raw bytes: what gRPC sends, and REST unless JSON is asked for
        return InferResponse(
            payload.id or generate_uuid(),
            self.name,
            [out],
            use_binary_outputs=payload.use_binary_outputs,
            requested_outputs=payload.request_outputs,
        )
