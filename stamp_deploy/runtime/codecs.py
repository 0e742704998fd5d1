"""Message codecs: how one protocol feature map is carried in a wire message (numpy only, no torch).

A codec has a name a sender asks for (:data:`NAMES`: dense fp32, fp16 and
per-channel int8, and sparse forms of each that send only chosen cells) and a
*wire tag* written in the message's ``codec`` metadata (:data:`TAGS`). Each
codec's tensors, metadata keys and decoding rule are specified in
docs/formats/wire-message.md (section Codecs), the normative text. A decoded
message is always the dense ``(1, C, H, W)`` feature, and the reader's payload
limit bounds it as well as the bytes on the wire, checked from the header
before anything is allocated.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..pack.io import PROTOCOL_BEV
from .wire import F32_MAX, MessageError, check_shape, json_ints, json_numbers, show, strict_json, tensor_entry

__all__ = [
    "Codec",
    "NAMES",
    "TAGS",
    "INDEX_KEY",
    "DTYPE_CODECS",
    "get_codec",
    "tag_codec",
    "encode_payload",
    "Layout",
    "read_layout",
    "build_feature",
    "message_size",
    "select_cells",
    "background",
]

TENSOR_KEY = PROTOCOL_BEV  # the broadcast feature is the adapter's output
INDEX_KEY = "cell_index"
NAMES = ("fp32", "fp16", "int8", "sparse-fp32", "sparse-fp16", "sparse-int8")
TAGS = ("raw", "int8", "sparse", "sparse-int8")
DTYPE_CODECS = {"float32": "fp32", "float16": "fp16"}  # the raw codec of each feature dtype
_VALUE_TAGS = {"raw": ("F16", "F32"), "int8": ("I8",), "sparse": ("F16", "F32"), "sparse-int8": ("I8",)}
_DTYPES = {
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I8": np.dtype("i1"),
    "U16": np.dtype("<u2"),
    "U32": np.dtype("<u4"),
}
_COUNT = re.compile(r"0|[1-9][0-9]{0,15}")


@dataclass(frozen=True)
class Codec:
    name: str  # what a sender asks for: fp32, fp16, int8, sparse-fp32, sparse-fp16, sparse-int8
    tag: str  # the wire tag in the message's metadata
    values: str  # dtype tag of the values on the wire: F32, F16 or I8

    @property
    def sparse(self) -> bool:
        return self.tag.startswith("sparse")

    @property
    def quantized(self) -> bool:
        return self.values == "I8"

    @property
    def dense(self) -> "Codec":
        """The same values without sparsity."""
        return get_codec(self.name.removeprefix("sparse-"))

    @property
    def as_sparse(self) -> "Codec":
        return self if self.sparse else get_codec(f"sparse-{self.name}")

    @property
    def out_dtype(self) -> np.dtype:
        """dtype of the decoded feature."""
        return np.dtype(np.float16) if self.values == "F16" else np.dtype(np.float32)

    @property
    def metadata_keys(self) -> tuple[str, ...]:
        """The metadata this codec adds to the base keys, in writing order."""
        return (("grid", "cells", "fill") if self.sparse else ()) + (("scale", "zero_point") if self.quantized else ())

    @property
    def tensor_keys(self) -> tuple[str, ...]:
        return (TENSOR_KEY, INDEX_KEY) if self.sparse else (TENSOR_KEY,)


def get_codec(name: str) -> Codec:
    """The codec called ``name`` (one of :data:`NAMES`)."""
    if name not in NAMES:
        raise MessageError(f"unknown codec {show(name)}: expected one of {', '.join(NAMES)}")
    values = {"fp32": "F32", "fp16": "F16", "int8": "I8"}[name.removeprefix("sparse-")]
    tag = (
        ("sparse" if name.startswith("sparse-") else "raw")
        if values != "I8"
        else ("sparse-int8" if name.startswith("sparse-") else "int8")
    )
    return Codec(name, tag, values)


def _from_wire(tag: str, values: str) -> Codec:
    dense = {"F32": "fp32", "F16": "fp16", "I8": "int8"}[values]
    return get_codec(f"sparse-{dense}" if tag.startswith("sparse") else dense)


def tag_codec(tag: str) -> Codec:
    """A codec with wire tag ``tag`` (one of :data:`TAGS`; the fp32 one for ``raw`` and ``sparse``): its
    metadata and tensor keys are those of every message with that tag."""
    return _from_wire(tag, "I8" if tag.endswith("int8") else "F32")


def _index_tag(cells: int) -> str:
    return "U16" if cells <= 1 << 16 else "U32"


def _float32_text(values: np.ndarray) -> tuple[str, np.ndarray]:
    """A JSON array of shortest float32 decimals, and the float32 values a reader gets back from it."""
    text = "[" + ",".join(str(np.float32(v)) for v in values) + "]"
    back = np.asarray([float(t) for t in text[1:-1].split(",")] if len(values) else [], np.float64).astype(np.float32)
    return text, back


# --------------------------------------------------------------------------- encode


def _quantize(x: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
    """Per-channel affine int8 of ``x`` (C, M); the range always includes 0 so that zero is exact.
    Ranges and scales in float64, the elementwise rounding in float32 (exact enough for 256 levels)."""
    x32 = x.astype(np.float32, copy=False)
    lo = np.minimum(x32.min(axis=1).astype(np.float64), 0.0) if x.shape[1] else np.zeros(x.shape[0])
    hi = np.maximum(x32.max(axis=1).astype(np.float64), 0.0) if x.shape[1] else np.zeros(x.shape[0])
    scale = (hi - lo) / 255.0
    if (scale * 255.0 > F32_MAX).any():
        c = int(np.argmax(scale))
        raise MessageError(f"Message.feature channel {c} spans {hi[c] - lo[c]:.3g}, too wide for int8 in float32")
    scale = np.where(scale > 0, np.maximum(scale, np.finfo(np.float32).tiny), 1.0)
    scale_text, scale32 = _float32_text(scale)
    zero = np.clip(np.rint(-128.0 - lo / scale32.astype(np.float64)), -128, 127).astype(np.int64)
    with np.errstate(over="ignore"):  # x / scale may overflow float32 for a huge value in a tiny channel: clipped below
        q = np.rint(x32 / scale32[:, None])
    q += zero[:, None].astype(np.float32)
    return np.clip(q, -128, 127).astype(np.int8), {
        "scale": scale_text,
        "zero_point": "[" + ",".join(str(int(z)) for z in zero) + "]",
    }


def _cast(where: str, x: np.ndarray, tag: str) -> np.ndarray:
    with np.errstate(over="ignore"):
        out = x.astype(_DTYPES[tag])
    if not np.isfinite(out).all():
        raise MessageError(f"{where} overflows {'float16 (largest 65504)' if tag == 'F16' else 'float32'}")
    return out


def _cell_indices(cells: Any, total: int) -> np.ndarray:
    """``cells`` (flat indices or a boolean mask over the grid) as sorted unique int64 indices."""
    arr = np.asarray(cells)
    if arr.dtype == bool:
        if arr.size != total:
            raise MessageError(f"cells mask has {arr.size} entries, the grid has {total} cells")
        return np.flatnonzero(arr.ravel())
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise MessageError(
            f"cells must be a boolean mask or a 1-D array of integer cell indices, got {arr.dtype} {arr.shape}"
        )
    idx = np.sort(arr.astype(np.int64))
    if idx.size and (idx[0] < 0 or idx[-1] >= total):
        raise MessageError(f"cells must be in 0..{total - 1}, got {int(idx[0])}..{int(idx[-1])}")
    if idx.size > 1 and (np.diff(idx) == 0).any():
        raise MessageError(f"cells repeats cell {int(idx[1:][np.diff(idx) == 0][0])}")
    return idx


def encode_payload(
    feature: np.ndarray, codec: Codec, cells: Any = None, fill: Any = None
) -> tuple[dict[str, str], list[tuple[str, str, list[int], bytes]]]:
    """(codec metadata, [(tensor key, dtype tag, shape, bytes)]) of a validated ``(1, C, H, W)`` float feature.

    Sparse codecs send ``cells`` (flat indices ``h*W + w`` or a boolean mask)
    and decode every other cell to ``fill`` (default: each channel's median).
    """
    _, c, h, w = feature.shape
    x = feature.reshape(c, h * w)
    if not codec.sparse:
        if cells is not None or fill is not None:
            raise MessageError(f"codec {codec.name} sends every cell: cells and fill are for sparse codecs")
        if codec.quantized:
            q, meta = _quantize(x)
            return meta, [(TENSOR_KEY, "I8", list(feature.shape), q.tobytes())]
        return {}, [
            (TENSOR_KEY, codec.values, list(feature.shape), _cast("Message.feature", feature, codec.values).tobytes())
        ]
    if cells is None:
        raise MessageError(f"codec {codec.name} needs the cells to send")
    idx = _cell_indices(cells, h * w)
    fill = background(feature) if fill is None else np.asarray(fill, np.float64).ravel()
    if fill.shape != (c,) or not np.isfinite(fill).all() or (np.abs(fill) > F32_MAX).any():
        raise MessageError(f"fill must be {c} finite float32 numbers, one per channel, got {show(fill)}")
    fill_text, fill32 = _float32_text(fill)
    _cast("fill", fill32, codec.values if not codec.quantized else "F32")
    sent = x[:, idx]
    meta = {"grid": f"[1,{c},{h},{w}]", "cells": str(idx.size), "fill": fill_text}
    if codec.quantized:
        q, qmeta = _quantize(sent)
        meta.update(qmeta)
        values = (TENSOR_KEY, "I8", [1, c, int(idx.size)], q.tobytes())
    else:
        values = (
            TENSOR_KEY,
            codec.values,
            [1, c, int(idx.size)],
            _cast("Message.feature", sent, codec.values).tobytes(),
        )
    tag = _index_tag(h * w)
    return meta, [values, (INDEX_KEY, tag, [int(idx.size)], idx.astype(_DTYPES[tag]).tobytes())]


def background(feature: np.ndarray, max_cells: int = 2048) -> np.ndarray:
    """Each channel's median over the grid (over an even subsample of at most ``max_cells`` cells): the
    default fill of sparse codecs."""
    c = feature.shape[1]
    x = feature.reshape(c, -1)
    step = max(1, -(-x.shape[1] // max_cells))
    return np.median(np.ascontiguousarray(x[:, ::step]), axis=1).astype(np.float64)  # contiguous: 8x faster here


def message_size(codec: Codec, shape: tuple[int, int, int, int], cells: int | None = None, header: int = 0) -> int:
    """Tensor bytes of a message (plus ``header`` bytes): exact, for any shape (e.g. the paper's 64x128x128)."""
    _, c, h, w = shape
    n = h * w if cells is None else int(cells)
    per_cell = c * _DTYPES[codec.values].itemsize + (_DTYPES[_index_tag(h * w)].itemsize if codec.sparse else 0)
    return header + n * per_cell


def select_cells(
    score: np.ndarray, count: int | None = None, threshold: float | None = None, order: np.ndarray | None = None
) -> tuple[np.ndarray, float | None]:
    """Flat indices of the cells to send, by ``score`` (H, W): the ``count`` highest (ties: lower index first;
    ``order``, the cells by decreasing score, may be passed when asking several times), or those above
    ``threshold``; and the threshold that selection amounts to (the lowest score sent)."""
    flat = np.asarray(score, np.float64).ravel()
    if count is not None:
        order = np.argsort(-flat, kind="stable") if order is None else order
        idx = np.sort(order[: max(0, int(count))])
    else:
        idx = np.flatnonzero(flat > threshold)
    return idx, (float(flat[idx].min()) if idx.size else None)


# --------------------------------------------------------------------------- decode


@dataclass(frozen=True)
class Layout:
    """What a checked header says is in the payload."""

    codec: Codec
    shape: tuple[int, int, int, int]  # of the decoded feature
    tensors: tuple[tuple[str, np.dtype, int, int], ...]  # (key, dtype, start, end) relative to the payload
    nbytes: int  # payload bytes
    cells: int | None = None
    fill: np.ndarray | None = None
    scale: np.ndarray | None = None
    zero_point: np.ndarray | None = None


def _offsets(key: str, offsets: Any, start: int, nbytes: int, what: str) -> None:
    well_typed = isinstance(offsets, list) and all(type(o) is int for o in offsets)
    if not well_typed or offsets != [start, start + nbytes]:
        raise MessageError(f"{key!r} data_offsets must be [{start}, {start + nbytes}] for {what}, got {show(offsets)}")


def _bounded(what: str, nbytes: int, max_payload: int) -> None:
    if nbytes > max_payload:
        raise MessageError(f"{what} would need {nbytes} bytes, more than max_payload ({max_payload})")


def _dense_layout(shape, vtag: str, vdtype: np.dtype, offsets, codec, max_payload: int) -> tuple[tuple, tuple, int]:
    """(dense shape, tensors, payload bytes) of a dense message; sizes bounded before any allocation."""
    check_shape(f"{TENSOR_KEY!r} shape", shape)
    dense = tuple(shape)
    nbytes = math.prod(shape) * vdtype.itemsize  # Python ints: no overflow, nothing allocated
    _bounded(f"tensor {shape} {vtag}", nbytes, max_payload)
    if codec.quantized:
        _bounded(f"decoded feature {shape} float32", math.prod(shape) * 4, max_payload)
    _offsets(TENSOR_KEY, offsets, 0, nbytes, f"{shape} {vtag}")
    return dense, ((TENSOR_KEY, vdtype, 0, nbytes),), nbytes


def _sparse_cells(meta: dict, codec, max_payload: int) -> tuple[list, int]:
    """The dense grid and the cell count of a sparse message's metadata, checked against each other."""
    grid = strict_json(meta["grid"], "metadata 'grid'")
    check_shape("metadata 'grid'", grid)
    _, c, h, w = grid
    if not _COUNT.fullmatch(meta["cells"]):
        raise MessageError(f"metadata 'cells' must be a decimal integer, got {show(meta['cells'])}")
    n = int(meta["cells"])
    if n > h * w:
        raise MessageError(f"metadata 'cells' is {n}, more than the {h}x{w} grid's {h * w} cells")
    _bounded(f"decoded feature {grid} {codec.out_dtype.name}", math.prod(grid) * codec.out_dtype.itemsize, max_payload)
    return grid, n


def _sparse_fill(meta: dict, channels: int, codec) -> np.ndarray:
    """The per-channel fill values of a sparse message; each must be finite in the codec's output dtype."""
    fill = json_numbers(meta, "fill", channels)
    if codec.out_dtype == np.float16:
        with np.errstate(over="ignore"):
            fill16 = fill.astype(np.float16)
        if not np.isfinite(fill16).all():
            i = int(np.flatnonzero(~np.isfinite(fill16))[0])
            raise MessageError(f"metadata 'fill'[{i}] = {fill[i]} overflows float16")
    return fill


def _sparse_layout(
    header: dict,
    meta: dict,
    shape,
    vtag: str,
    vdtype: np.dtype,
    offsets,
    codec,
    max_payload: int,
    extra: dict[str, Any],
) -> tuple[tuple, tuple, int]:
    """(dense shape, tensors, payload bytes) of a sparse message (values then cell indices); adds ``cells`` and
    ``fill`` to ``extra``. Sizes bounded before any allocation."""
    grid, n = _sparse_cells(meta, codec, max_payload)
    _, c, h, w = grid
    if shape != [1, c, n] or any(type(d) is not int for d in shape):
        raise MessageError(
            f"{TENSOR_KEY!r} shape must be [1, C, cells] = [1, {c}, {n}] (from 'grid' and 'cells'), got {show(shape)}"
        )
    itag = _index_tag(h * w)
    got, idtype, ishape, ioffsets = tensor_entry(header, INDEX_KEY, {t: _DTYPES[t] for t in ("U16", "U32")})
    if got != itag:
        raise MessageError(f"{INDEX_KEY!r} dtype must be {itag!r} for a {h}x{w} grid, got {got!r}")
    if ishape != [n] or any(type(d) is not int for d in ishape):
        raise MessageError(f"{INDEX_KEY!r} shape must be [cells] = [{n}], got {show(ishape)}")
    vbytes, ibytes = c * n * vdtype.itemsize, n * idtype.itemsize
    nbytes = vbytes + ibytes
    _bounded(f"tensors of {n} cells", nbytes, max_payload)
    _offsets(TENSOR_KEY, offsets, 0, vbytes, f"[1, {c}, {n}] {vtag}")
    _offsets(INDEX_KEY, ioffsets, vbytes, ibytes, f"[{n}] {itag} after the values")
    extra.update(cells=n, fill=_sparse_fill(meta, c, codec))
    return tuple(grid), ((TENSOR_KEY, vdtype, 0, vbytes), (INDEX_KEY, idtype, vbytes, nbytes)), nbytes


def _quantization(meta: dict, channels: int) -> dict[str, np.ndarray]:
    """The per-channel scales (positive, 255 * scale finite in float32) and zero points of a quantized message."""
    scale = json_numbers(meta, "scale", channels)
    bad = np.flatnonzero(~(scale > 0))
    if bad.size:
        i = int(bad[0])
        raise MessageError(f"metadata 'scale'[{i}] must be positive, got {scale[i]:g} (as float32)")
    big = np.flatnonzero(scale.astype(np.float64) * 255.0 > F32_MAX)
    if big.size:
        i = int(big[0])
        raise MessageError(f"metadata 'scale'[{i}] = {scale[i]:g} is too large: 255 * scale overflows float32")
    return {"scale": scale, "zero_point": json_ints(meta, "zero_point", channels, -128, 127)}


def read_layout(header: dict, meta: dict, max_payload: int) -> Layout:
    """The payload layout of a message whose metadata keys were checked; sizes bounded before any allocation."""
    tag = meta["codec"]
    vtag, vdtype, shape, offsets = tensor_entry(header, TENSOR_KEY, {t: _DTYPES[t] for t in _VALUE_TAGS[tag]})
    codec = _from_wire(tag, vtag)
    extra: dict[str, Any] = {}
    if not codec.sparse:
        dense, tensors, nbytes = _dense_layout(shape, vtag, vdtype, offsets, codec, max_payload)
    else:
        dense, tensors, nbytes = _sparse_layout(header, meta, shape, vtag, vdtype, offsets, codec, max_payload, extra)
    if codec.quantized:
        extra.update(_quantization(meta, dense[1]))
    return Layout(codec, dense, tensors, nbytes, **extra)


def _check_indices(idx: np.ndarray, h: int, w: int) -> None:
    if not idx.size:
        return
    out = np.flatnonzero(idx >= h * w)
    if out.size:
        i = int(out[0])
        raise MessageError(f"{INDEX_KEY}[{i}] = {int(idx[i])} is outside the {h}x{w} grid ({h * w} cells)")
    d = np.diff(idx.astype(np.int64))
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0])
        if d[i] == 0:
            raise MessageError(f"{INDEX_KEY} repeats cell {int(idx[i])} (positions {i} and {i + 1})")
        raise MessageError(
            f"{INDEX_KEY} must be strictly increasing: cell {int(idx[i])} at position {i} "
            f"is followed by {int(idx[i + 1])}"
        )


def build_feature(view: memoryview, base: int, layout: Layout) -> np.ndarray:
    """The decoded ``(1, C, H, W)`` feature (read-only); a zero-copy view of ``view`` for raw messages
    when ``view`` is read-only. Index and value checks that need the payload happen here."""
    codec = layout.codec
    _, c, h, w = layout.shape
    _, vdtype, start, end = layout.tensors[0]
    values = np.frombuffer(view, dtype=vdtype, count=(end - start) // vdtype.itemsize, offset=base + start)
    if codec.quantized:
        values = (
            values.astype(np.float32).reshape(c, -1) - layout.zero_point[:, None].astype(np.float32)
        ) * layout.scale[:, None]
    elif not view.readonly:
        values = values.copy()  # never alias memory the caller may still change
    values = values.astype(values.dtype.newbyteorder("="), copy=False)
    if not codec.sparse:
        out = values.reshape(layout.shape)
    else:
        _, idtype, istart, _ = layout.tensors[1]
        idx = np.frombuffer(view, dtype=idtype, count=layout.cells, offset=base + istart)
        _check_indices(idx, h, w)
        out = np.empty((c, h * w), codec.out_dtype)
        out[:] = layout.fill.astype(codec.out_dtype)[:, None]
        out[:, idx.astype(np.intp)] = values.reshape(c, layout.cells)
        out = out.reshape(layout.shape)
    out.flags.writeable = False
    return out
