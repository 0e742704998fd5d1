"""The I/O contract of each pack kind, as data (no torch).

One description per pack kind, read by everything that needs it: the exporter
names the graphs' inputs and outputs from it, the manifests validate against
it, the Triton layout and ``stamp serve`` render their configs from it, and the
runtime checks and converts tensors with its one dtype map.

``"pair"`` (a group pack)::

    adapter        local_bev    (batch, C, H, W) -> protocol_bev (batch, C', H', W')
    reverter       protocol_bev (batch, C', H', W') -> local_bev (batch, C, H, W)
    reverter_warp  protocol_bev (batch, C', H', W'), theta (batch, 2, 3)
                   -> local_bev (batch, C, H, W) warped into the receiver's frame

each with optional ``fp16`` (fp16 weights, fp32 I/O) and ``int8`` (QDQ, fp32 I/O)
twins, stored under the model keys ``adapter.fp16``, ``reverter.int8``, ...
``reverter_warp`` is composed from the reverter of the same precision (its
graph followed by ONNX ``AffineGrid`` + ``GridSample``: bilinear, zero padding,
``align_corners=0``, the field's warp): what a receiving vehicle runs, one call
per group and frame. ``theta`` is the 2x3 affine map of normalised ego-grid
coordinates to normalised sender-grid coordinates
(:func:`stamp_deploy.geometry.pose.bev_affine_theta`). The adapter and reverter
are the pack's *networks* (:data:`SERVED_ROLES`: what a server serves and a
Triton layout holds).

``"agent"`` (an agent pack)::

    fusion_decoder  features (agents, C, H, W) -> the head's raw outputs (names are the head's)

Tolerances (why these values: :mod:`stamp_deploy.export.parity`): fp32 graphs
within :data:`FP32_ATOL` absolute of torch (a warped graph within :data:`WARP_RTOL`
of the largest reference magnitude); fp16-weight twins within
:data:`FP16_RTOL` of the largest reference magnitude and, on the downstream
task metric, within :data:`TASK_TOLERANCE` of the fp32 pack; int8 twins are
judged by the task metric only, within :data:`INT8_TASK_TOLERANCE`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

__all__ = [
    "FP32_ATOL",
    "FP16_RTOL",
    "WARP_RTOL",
    "TASK_TOLERANCE",
    "INT8_TASK_TOLERANCE",
    "DType",
    "DTYPES",
    "MANIFEST_DTYPES",
    "dtype",
    "dtype_of_numpy",
    "dtype_of_onnx",
    "dtype_of_kserve",
    "Axis",
    "TensorIO",
    "ModelIO",
    "Twin",
    "PackIO",
    "FP32_PRECISION",
    "TWINS",
    "PRECISIONS",
    "LOCAL_BEV",
    "PROTOCOL_BEV",
    "THETA",
    "SERVED_ROLES",
    "AGENT_INPUT",
    "AGENT_MODEL",
    "BATCH_AXIS",
    "AGENTS_AXIS",
    "MAX_AGENTS",
    "PAIR",
    "AGENT",
    "PACK_IO",
    "pack_io",
]

# -- tolerances ------------------------------------------------------------------------------------

FP32_ATOL = 1e-4  # fp32 ONNX graph against torch: max absolute difference
FP16_RTOL = 1e-2  # fp16-weight twin against fp32 torch: max difference / largest reference magnitude
# A warped fp32 graph against torch: max difference / largest reference magnitude. Sample coordinates computed in
# float32 by two implementations differ by ~1e-5 cells, so the difference grows with the map's local gradient
# (measured ~1.3e-5 of the largest magnitude on N(0, 1) maps; float32 torch itself is as far from float64).
WARP_RTOL = 1e-4
TASK_TOLERANCE = 0.005  # fp16 twins: task metric against the fp32 pack
INT8_TASK_TOLERANCE = 0.01  # int8 twins: task metric against the fp32 pack


# -- the one dtype map -----------------------------------------------------------------------------


@dataclass(frozen=True)
class DType:
    """One tensor element type under each of its names."""

    name: str  # in manifests (and numpy's name for it)
    numpy: np.dtype
    kserve: str  # KServe v2 / Triton HTTP ``datatype``
    triton: str  # Triton ModelConfig ``data_type``
    onnx: int  # onnx.TensorProto element type


DTYPES: dict[str, DType] = {
    "float32": DType("float32", np.dtype(np.float32), "FP32", "TYPE_FP32", 1),
    "float16": DType("float16", np.dtype(np.float16), "FP16", "TYPE_FP16", 10),
}
MANIFEST_DTYPES = tuple(DTYPES)  # the dtypes a manifest may declare for a tensor


def dtype(name: str) -> DType:
    """The DType of a manifest dtype name; KeyError naming the known ones otherwise."""
    try:
        return DTYPES[name]
    except KeyError:
        raise KeyError(f"dtype {name!r}: expected one of {', '.join(DTYPES)}") from None


def dtype_of_numpy(value: Any) -> DType | None:
    """The DType of a numpy dtype (any byte order), or None when packs do not carry it."""
    d = np.dtype(value)
    return DTYPES.get(d.newbyteorder("=").name)


def dtype_of_onnx(elem_type: int) -> DType | None:
    """The DType of an onnx.TensorProto element type, or None when packs do not carry it."""
    return next((d for d in DTYPES.values() if d.onnx == elem_type), None)


def dtype_of_kserve(datatype: str) -> DType | None:
    """The DType of a KServe v2 ``datatype`` (``FP32``, ``FP16``), or None."""
    return next((d for d in DTYPES.values() if d.kserve == datatype), None)


# -- tensors, models, packs ------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """A dynamic axis of a tensor: its index, its name in the exported graph, and its largest size."""

    index: int
    name: str
    max: int


@dataclass(frozen=True)
class TensorIO:
    """One input or output of a graph. ``name`` None: any name (the agent pack's head outputs)."""

    name: str | None
    dtypes: tuple[str, ...] = MANIFEST_DTYPES
    dynamic_axes: tuple[Axis, ...] = ()
    dims: tuple[int, ...] | None = None  # fixed sizes of the axes after the first (None: those of a FeatureSpec)


@dataclass(frozen=True)
class ModelIO:
    """One graph of a pack: its role (the model key without a twin suffix), file and tensors.

    ``composes``: the role whose graph (of the same precision) this one extends,
    for a model made from another rather than exported from torch."""

    role: str
    file: str
    inputs: tuple[TensorIO, ...]
    outputs: tuple[TensorIO, ...]
    composes: str | None = None

    @property
    def input(self) -> TensorIO:
        """The first input: the feature map (every pack graph has one; ``reverter_warp`` also takes ``theta``)."""
        return self.inputs[0]

    @property
    def output(self) -> TensorIO:
        """The single output (a pair's models); the agent pack has a variable number."""
        if len(self.outputs) != 1:
            raise ValueError(f"{self.role}: has {len(self.outputs)} outputs, not one")
        return self.outputs[0]


@dataclass(frozen=True)
class Twin:
    """A reduced-precision twin of every model of a pack: ``ROLE.KEY`` in the manifest, ``ROLE.KEY.onnx`` on disk.

    ``rtol``: its elementwise bound against fp32 torch (None: reported only);
    ``task_tolerance``: the largest change of the task metric against the fp32 pack."""

    key: str
    precision: str  # ModelEntry.precision
    rtol: float | None
    task_tolerance: float


FP32_PRECISION = "fp32"
TWINS = (Twin("fp16", "fp16-weights", FP16_RTOL, TASK_TOLERANCE), Twin("int8", "int8-qdq", None, INT8_TASK_TOLERANCE))
PRECISIONS = (FP32_PRECISION, *(t.precision for t in TWINS))  # every ModelEntry.precision


@dataclass(frozen=True)
class PackIO:
    """The I/O description of one pack kind."""

    kind: str
    models: tuple[ModelIO, ...]
    twins: tuple[Twin, ...] = ()
    atol: float = FP32_ATOL  # fp32 graphs against torch

    @property
    def roles(self) -> tuple[str, ...]:
        return tuple(m.role for m in self.models)

    @property
    def networks(self) -> tuple[str, ...]:
        """The roles exported from torch (not composed from another model)."""
        return tuple(m.role for m in self.models if m.composes is None)

    def model(self, role: str) -> ModelIO:
        for m in self.models:
            if m.role == role:
                return m
        raise KeyError(f"{self.kind} pack: no model {role!r} (expected {', '.join(self.roles)})")

    def twin(self, key: str) -> Twin:
        for t in self.twins:
            if t.key == key:
                return t
        raise KeyError(f"{self.kind} pack: no twin {key!r} (expected {', '.join(t.key for t in self.twins) or 'none'})")

    def key(self, role: str, twin: str | None = None) -> str:
        """The manifest's model key: ``adapter``, ``adapter.fp16``, ..."""
        self.model(role)
        return role if twin is None else f"{role}.{self.twin(twin).key}"

    def file(self, role: str, twin: str | None = None) -> str:
        """The file a model is stored in: ``adapter.onnx``, ``adapter.fp16.onnx``, ..."""
        base = self.model(role).file
        return base if twin is None else f"{base[: -len('.onnx')]}.{self.twin(twin).key}.onnx"

    def keys(self) -> Iterator[tuple[str, str, Twin | None]]:
        """(model key, role, twin or None) of every model a pack of this kind may hold, fp32 first."""
        for twin in (None, *self.twins):
            for m in self.models:
                yield self.key(m.role, twin and twin.key), m.role, twin

    def precision(self, twin: str | None = None) -> str:
        return FP32_PRECISION if twin is None else self.twin(twin).precision


LOCAL_BEV = "local_bev"  # the agent's own BEV feature
PROTOCOL_BEV = "protocol_bev"  # the same scene in the group's protocol space (what is broadcast)
THETA = "theta"  # per received map, the 2x3 affine map of normalised ego-grid to sender-grid coordinates
AGENT_INPUT = "features"
AGENT_MODEL = "fusion_decoder.onnx"

BATCH_AXIS = Axis(0, "batch", 1024)  # a pair model's leading axis (torch.export bound)
_BATCH = (BATCH_AXIS,)
PAIR = PackIO(
    kind="pair",
    models=(
        ModelIO(
            "adapter",
            "adapter.onnx",
            (TensorIO(LOCAL_BEV, dynamic_axes=_BATCH),),
            (TensorIO(PROTOCOL_BEV, dynamic_axes=_BATCH),),
        ),
        ModelIO(
            "reverter",
            "reverter.onnx",
            (TensorIO(PROTOCOL_BEV, dynamic_axes=_BATCH),),
            (TensorIO(LOCAL_BEV, dynamic_axes=_BATCH),),
        ),
        ModelIO(
            "reverter_warp",
            "reverter_warp.onnx",
            (TensorIO(PROTOCOL_BEV, dynamic_axes=_BATCH), TensorIO(THETA, ("float32",), _BATCH, dims=(2, 3))),
            (TensorIO(LOCAL_BEV, dynamic_axes=_BATCH),),
            composes="reverter",
        ),
    ),
    twins=TWINS,
)
SERVED_ROLES = PAIR.networks  # what `stamp serve` serves of a pack and its Triton layout holds: adapter, reverter

AGENTS_AXIS = Axis(0, "agents", 64)  # the fusion layer's stack of agents, ego first
MAX_AGENTS = AGENTS_AXIS.max
_AGENTS = (AGENTS_AXIS,)
AGENT = PackIO(
    kind="agent",
    models=(ModelIO("fusion_decoder", AGENT_MODEL, (TensorIO(AGENT_INPUT, dynamic_axes=_AGENTS),), (TensorIO(None),)),),
)

PACK_IO: dict[str, PackIO] = {p.kind: p for p in (PAIR, AGENT)}


def pack_io(kind: str) -> PackIO:
    """The I/O description of pack kind ``kind`` (``"pair"`` or ``"agent"``)."""
    try:
        return PACK_IO[kind]
    except KeyError:
        raise KeyError(f"pack kind {kind!r}: expected one of {', '.join(PACK_IO)}") from None
