"""The wire message: one broadcast protocol feature map, as a versioned byte format (no torch).

A vehicle broadcasts its bird's-eye-view *protocol* feature map to its peers as
one self-describing byte string. The layout is that of a safetensors file with
one tensor (two for the sparse codecs), so any safetensors reader can open a message (for
debugging, or to replay recorded traffic), while this module reads and writes
it with the standard library and numpy only: it sits on the vehicle runtime
path, where neither torch nor the safetensors package is installed.

The format (byte layout, header, metadata, limits, writer conventions, the
order of the reader's checks) is specified in docs/formats/wire-message.md, its
normative text; the codecs' tensors are read and written by
:mod:`stamp_deploy.runtime.codecs`. :func:`encode` writes the format and
:func:`decode` checks all of it: any problem, whatever the input bytes, raises
:class:`MessageError` naming it, and nothing is allocated before the header's
sizes are checked against the reader's limits.
"""

from __future__ import annotations

import json
import math
import numbers
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from .codecs import (
    DTYPE_CODECS,
    TAGS,
    TENSOR_KEY,
    Codec,
    Layout,
    build_feature,
    encode_payload,
    get_codec,
    read_layout,
    tag_codec,
)
from .wire import MAX_DIM, MessageError, check_finite, check_shape, exact_keys, json_type, show, strict_json

__all__ = [
    "MESSAGE_VERSION",
    "MAX_HEADER_BYTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_DIM",
    "MAX_STRING_CHARS",
    "FORMAT",
    "TENSOR_KEY",
    "CODECS",
    "MessageError",
    "Message",
    "encode",
    "Encoder",
    "decode",
    "Header",
    "read_header",
    "header_of",
]

MESSAGE_VERSION = 1
MAX_HEADER_BYTES = 64 * 1024
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_STRING_CHARS = 256
FORMAT = "stamp-message"
CODECS = TAGS  # wire tags a reader knows: raw, int8, sparse, sparse-int8

_PREFIX = 8  # bytes of the header-length prefix
_ALIGN = 8  # encode() pads the header so the tensor starts at a multiple of this
_DTYPE_TAGS = {"float16": "F16", "float32": "F32"}
_STRING_FIELDS = ("protocol_id", "protocol_version", "group", "sender")
_METADATA_KEYS = ("format", "version", "codec", *_STRING_FIELDS, "timestamp", "pose")
_NUMBER = re.compile(r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?")  # JSON number grammar, ASCII digits


@dataclass(frozen=True, eq=False)
class Message:
    """One broadcast protocol feature map and who sent it, when and from where.

    ``timestamp`` is in seconds; ``pose`` is ``(x, y, z, roll, yaw, pitch)`` in
    metres and degrees (OPV2V ``lidar_pose`` order); ``feature`` is a
    ``(1, C, H, W)`` float16 or float32 array. Messages from :func:`decode` are
    valid and their ``feature`` is read-only; :func:`encode` validates the rest.

    Two messages are equal when their fields are equal and their features have
    the same dtype, shape and bits (what goes on the wire). A message holds an
    array, so it is not hashable.
    """

    protocol_id: str
    protocol_version: str
    group: str
    sender: str
    timestamp: float
    pose: tuple[float, float, float, float, float, float]
    feature: np.ndarray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Message):
            return NotImplemented
        fields = ("protocol_id", "protocol_version", "group", "sender", "timestamp")
        return (
            all(getattr(self, f) == getattr(other, f) for f in fields)
            and tuple(self.pose) == tuple(other.pose)
            and _same_bits(self.feature, other.feature)
        )

    def __repr__(self) -> str:
        f = self.feature
        desc = f"<{f.dtype.name} array {f.shape}>" if isinstance(f, np.ndarray) else repr(f)
        return (
            f"Message(protocol_id={self.protocol_id!r}, protocol_version={self.protocol_version!r}, "
            f"group={self.group!r}, sender={self.sender!r}, timestamp={self.timestamp!r}, "
            f"pose={self.pose!r}, feature={desc})"
        )


def _same_bits(a: Any, b: Any) -> bool:
    if a is b:
        return True
    if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
        return False
    if a.dtype.name != b.dtype.name or a.shape != b.shape:
        return False
    if a.dtype.kind != "f":
        return bool(np.array_equal(a, b))
    bits = f"<u{a.dtype.itemsize}"  # compare bit patterns: -0.0 != 0.0 on the wire
    little = a.dtype.newbyteorder("<")
    return bool(np.array_equal(a.astype(little, copy=False).view(bits), b.astype(little, copy=False).view(bits)))


# --------------------------------------------------------------------------- encode


def encode(msg: Message, codec: str | Codec | None = None, cells: Any = None, fill: Any = None) -> bytes:
    """The wire bytes of ``msg`` (see the module docstring); raises :class:`MessageError` if it is invalid.

    ``codec`` (see :mod:`stamp_deploy.runtime.codecs`): ``None`` sends the
    feature as it is (``raw``, its own dtype); ``fp32``, ``fp16``, ``int8``,
    ``sparse-fp32``, ``sparse-fp16`` or ``sparse-int8`` convert it. Sparse
    codecs send only ``cells`` (flat indices ``h*W + w`` or an (H, W) boolean
    mask); every other cell decodes to ``fill`` (default: each channel's median).
    """
    return Encoder(msg).encode(codec, cells, fill)


class Encoder:
    """``msg`` validated once, to be encoded in several ways (what a sender under a byte budget does)."""

    def __init__(self, msg: Message):
        if not isinstance(msg, Message):
            raise MessageError(f"encode() expects a Message, got {type(msg).__name__}")
        for name in _STRING_FIELDS:
            _check_text(f"Message.{name}", getattr(msg, name))
        timestamp = _real("Message.timestamp", msg.timestamp)
        pose = _encode_pose(msg.pose)
        self.feature = _encode_feature(msg.feature)
        self._base = {
            "format": FORMAT,
            "version": str(MESSAGE_VERSION),
            "codec": "",
            **{name: getattr(msg, name) for name in _STRING_FIELDS},
            "timestamp": repr(timestamp),  # shortest round-trip decimal, e.g. "1712345678.25"
            "pose": json.dumps(pose, separators=(",", ":"), allow_nan=False),
        }

    def encode(self, codec: str | Codec | None = None, cells: Any = None, fill: Any = None) -> bytes:
        if codec is None:
            codec = DTYPE_CODECS[self.feature.dtype.name]
        chosen = codec if isinstance(codec, Codec) else get_codec(codec)
        extra, tensors = encode_payload(self.feature, chosen, cells, fill)
        header: dict = {"__metadata__": {**self._base, "codec": chosen.tag, **extra}}
        offset = 0
        for key, tag, shape, data in tensors:
            header[key] = {"dtype": tag, "shape": shape, "data_offsets": [offset, offset + len(data)]}
            offset += len(data)
        text = json.dumps(header, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode("utf-8")
        text += b" " * (-(_PREFIX + len(text)) % _ALIGN)
        if len(text) > MAX_HEADER_BYTES:
            raise MessageError(f"header would be {len(text)} bytes, more than MAX_HEADER_BYTES ({MAX_HEADER_BYTES})")
        return b"".join((len(text).to_bytes(_PREFIX, "little"), text, *(t[3] for t in tensors)))


def _encode_feature(feature: Any) -> np.ndarray:
    """``feature`` validated, as a C-contiguous little-endian array."""
    if not isinstance(feature, np.ndarray):
        raise MessageError(f"Message.feature must be a numpy array, got {type(feature).__name__}")
    if feature.dtype.name not in _DTYPE_TAGS:
        raise MessageError(f"Message.feature dtype must be float16 or float32, got {feature.dtype}")
    check_shape("Message.feature shape", list(feature.shape))
    if feature.nbytes > MAX_PAYLOAD_BYTES:
        raise MessageError(
            f"Message.feature is {feature.nbytes} bytes, more than MAX_PAYLOAD_BYTES ({MAX_PAYLOAD_BYTES})"
        )
    check_finite("Message.feature", feature)
    return np.ascontiguousarray(feature, dtype=feature.dtype.newbyteorder("<"))


# --------------------------------------------------------------------------- decode


def decode(
    data: bytes | bytearray | memoryview,
    expect_shape: tuple[int, ...] | None = None,
    expect_dtype: str | None = None,
    max_payload: int = MAX_PAYLOAD_BYTES,
) -> Message:
    """The message in ``data``, checked strictly against the format (docs/formats/wire-message.md).

    ``expect_shape`` (e.g. ``(1, 64, 100, 352)``) and ``expect_dtype``
    (``"float16"`` or ``"float32"``, of the decoded feature) refuse a
    well-formed message that does not fit the receiver's protocol;
    ``max_payload`` bounds the tensor bytes and the decoded feature's bytes,
    checked from the header before anything is allocated.

    Any problem with ``data``, whatever its bytes, raises :class:`MessageError`
    and nothing else. (Invalid *arguments* -- an ``expect_dtype`` that is no
    float dtype name, a negative ``max_payload`` -- are programming errors and
    raise ``TypeError``/``ValueError`` before ``data`` is looked at.)

    The feature is read-only. For a ``raw`` message in a read-only buffer
    (``bytes``, a read-only memoryview) it is a zero-copy view of it, which
    keeps the buffer alive; a writable buffer (``bytearray``...) is copied, so
    that changing it later cannot change a validated message. Other codecs
    decode into a new array.
    """
    want_shape, want_dtype = _check_expectations(expect_shape, expect_dtype, max_payload)
    head = read_header(data, max_payload)
    if want_shape is not None and head.shape != want_shape:
        raise MessageError(f"feature shape {head.shape} does not match the expected {want_shape}")
    if want_dtype is not None and head.layout.codec.out_dtype.name != want_dtype:
        raise MessageError(f"feature dtype {head.layout.codec.out_dtype.name} does not match the expected {want_dtype}")
    return head.message(data)


@dataclass(frozen=True)
class Header:
    """A message's checked header: who sent what, when and from where, and the payload's layout, read without
    decoding the payload (what a receiver checks before it spends memory or time on a message)."""

    protocol_id: str
    protocol_version: str
    group: str
    sender: str
    timestamp: float
    pose: tuple[float, float, float, float, float, float]
    layout: Layout
    header_bytes: int  # the length prefix and the header: where the payload starts

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.layout.shape

    def message(self, data: bytes | bytearray | memoryview) -> Message:
        """The message of ``data`` (the bytes this header was read from): its payload decoded and checked."""
        view = _byte_view(data)
        layout = self.layout
        available = len(view) - self.header_bytes
        if available < layout.nbytes:
            raise MessageError(
                f"payload is short: {available} bytes after the header, the tensor needs {layout.nbytes}"
            )
        if available > layout.nbytes:
            raise MessageError(f"{available - layout.nbytes} trailing bytes after the {layout.nbytes}-byte tensor")
        feature = build_feature(view, self.header_bytes, layout)
        check_finite("feature", feature)
        return Message(
            self.protocol_id, self.protocol_version, self.group, self.sender, self.timestamp, self.pose, feature
        )


def read_header(data: bytes | bytearray | memoryview, max_payload: int = MAX_PAYLOAD_BYTES) -> Header:
    """The checked :class:`Header` of the message in ``data``; its payload is neither read nor allocated.
    Raises :class:`MessageError`."""
    view = _byte_view(data)
    n, meta, layout = _read_header(view, max_payload)
    for name in _STRING_FIELDS:
        _check_text(f"metadata {name!r}", meta[name])
    return Header(
        meta["protocol_id"],
        meta["protocol_version"],
        meta["group"],
        meta["sender"],
        _parse_timestamp(meta["timestamp"]),
        _parse_pose(meta["pose"]),
        layout,
        _PREFIX + n,
    )


def header_of(data: bytes | bytearray | memoryview, max_payload: int = MAX_PAYLOAD_BYTES) -> dict:
    """What a message's checked header says, without decoding its payload: codec name and wire tag,
    decoded shape, cells sent (sparse codecs), tensor and total bytes."""
    view = _byte_view(data)
    n, meta, layout = _read_header(view, max_payload)
    total = layout.shape[2] * layout.shape[3]
    cells = total if layout.cells is None else layout.cells
    return {
        "codec": layout.codec.name,
        "wire_codec": layout.codec.tag,
        "shape": list(layout.shape),
        "cells": cells,
        "total_cells": total,
        "header_bytes": _PREFIX + n,
        "tensor_bytes": layout.nbytes,
        "bytes": len(view),
    }


def _read_header(view: memoryview, max_payload: int):
    total = len(view)
    if total < _PREFIX:
        raise MessageError(f"message is {total} bytes, too short for the {_PREFIX}-byte header length")
    n = int.from_bytes(view[:_PREFIX], "little")
    if n > MAX_HEADER_BYTES:
        raise MessageError(f"header length {n} exceeds MAX_HEADER_BYTES ({MAX_HEADER_BYTES})")
    if n > total - _PREFIX:
        raise MessageError(f"header length {n} is larger than the {total - _PREFIX} bytes after the length prefix")
    header = _parse_header(bytes(view[_PREFIX : _PREFIX + n]))
    meta = _check_metadata(header)
    return n, meta, read_layout(header, meta, max_payload)


def _encode_pose(pose: Any) -> list[float]:
    try:
        items = list(pose)
    except TypeError:
        raise MessageError(f"Message.pose must be a sequence of 6 numbers, got {type(pose).__name__}") from None
    if len(items) != 6:
        raise MessageError(f"Message.pose must have 6 numbers (x, y, z, roll, yaw, pitch), got {len(items)}")
    return [_real(f"Message.pose[{i}]", v) for i, v in enumerate(items)]


def _check_expectations(expect_shape: Any, expect_dtype: Any, max_payload: Any):
    want_shape = None
    if expect_shape is not None:
        want_shape = tuple(int(d) for d in expect_shape)
    if expect_dtype is not None and expect_dtype not in _DTYPE_TAGS:
        raise ValueError(f"expect_dtype must be 'float16' or 'float32', got {expect_dtype!r}")
    if isinstance(max_payload, bool) or not isinstance(max_payload, numbers.Integral):
        raise TypeError(f"max_payload must be an integer, got {type(max_payload).__name__}")
    if max_payload < 0:
        raise ValueError(f"max_payload must be >= 0, got {max_payload}")
    return want_shape, expect_dtype


def _byte_view(data: Any) -> memoryview:
    """``data`` as a flat memoryview of unsigned bytes."""
    try:
        view = memoryview(data)
    except TypeError:
        raise MessageError(f"message must be a bytes-like object, got {type(data).__name__}") from None
    except ValueError as e:  # a released memoryview
        raise MessageError(f"message buffer is unusable: {e}") from None
    if not view.c_contiguous:
        raise MessageError("message must be a C-contiguous bytes-like object, got a strided buffer")
    if view.format != "B" or view.ndim != 1:
        view = view.cast("B")  # any C-contiguous buffer casts to bytes
    return view


def _parse_header(raw: bytes) -> dict:
    if not raw:
        raise MessageError("header is empty (header length 0)")
    text = raw.rstrip(b" ")
    if not text.startswith(b"{"):
        raise MessageError(f"header is not a JSON object: it must start with '{{', got {show(raw[:16])}")
    if not text.endswith(b"}"):
        raise MessageError(
            f"header is not a JSON object: it must end with '}}' (only spaces may follow), got {show(text[-16:])}"
        )
    try:
        decoded = text.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MessageError(f"header is not valid UTF-8: {e}") from None
    header = strict_json(decoded, "header")
    if not isinstance(header, dict):  # cannot happen after the brace checks; kept for clarity
        raise MessageError(f"header must be a JSON object, got {type(header).__name__}")
    return header


def _check_metadata(header: dict) -> dict:
    if "__metadata__" not in header:
        raise MessageError(f"header has no '__metadata__' (not a stamp message?); keys: {show(sorted(header))}")
    meta = header["__metadata__"]
    if not isinstance(meta, dict):
        raise MessageError(f"'__metadata__' must be a JSON object, got {json_type(meta)}")
    for key, value in meta.items():
        if not isinstance(value, str):
            raise MessageError(f"metadata {show(key)} must be a string, got {json_type(value)}")
    if "format" not in meta:
        raise MessageError(f"metadata has no 'format' (not a stamp message?); keys: {show(sorted(meta))}")
    if meta["format"] != FORMAT:
        raise MessageError(f"metadata 'format' must be {FORMAT!r}, got {show(meta['format'])}")
    if "version" not in meta:
        raise MessageError("metadata has no 'version'")
    if meta["version"] != str(MESSAGE_VERSION):
        raise MessageError(
            f"unknown message version {show(meta['version'])} (this reader knows {str(MESSAGE_VERSION)!r})"
        )
    if "codec" not in meta:
        raise MessageError("metadata has no 'codec'")
    if meta["codec"] not in CODECS:
        raise MessageError(f"unknown codec {show(meta['codec'])} (this reader knows {', '.join(CODECS)})")
    codec = tag_codec(meta["codec"])
    exact_keys("metadata", meta, _METADATA_KEYS + codec.metadata_keys)
    exact_keys("header", header, ("__metadata__", *codec.tensor_keys))
    return meta


def _parse_timestamp(text: str) -> float:
    if not _NUMBER.fullmatch(text):
        raise MessageError(f"metadata 'timestamp' must be a decimal number, got {show(text)}")
    value = float(text)
    if not math.isfinite(value):
        raise MessageError(f"metadata 'timestamp' is not finite: {show(text)}")
    return value


def _parse_pose(text: str) -> tuple[float, float, float, float, float, float]:
    pose = strict_json(text, "metadata 'pose'", parse_int=float)  # every number a float: no int overflow
    if not isinstance(pose, list):
        raise MessageError(f"metadata 'pose' must be a JSON array of 6 numbers, got {json_type(pose)}")
    if len(pose) != 6:
        raise MessageError(f"metadata 'pose' must have 6 numbers (x, y, z, roll, yaw, pitch), got {len(pose)}")
    for i, v in enumerate(pose):
        if not isinstance(v, float):
            raise MessageError(f"metadata 'pose'[{i}] must be a number, got {json_type(v)}")
        if not math.isfinite(v):
            raise MessageError(f"metadata 'pose'[{i}] is not finite: {v}")
    return tuple(pose)  # type: ignore[return-value]


# --------------------------------------------------------------------------- shared checks


def _check_text(where: str, value: Any) -> None:
    if not isinstance(value, str):
        raise MessageError(f"{where} must be a string, got {type(value).__name__}")
    if not value:
        raise MessageError(f"{where} must not be empty")
    if len(value) > MAX_STRING_CHARS:
        raise MessageError(f"{where} is {len(value)} characters, more than {MAX_STRING_CHARS}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise MessageError(f"{where} is not valid Unicode (lone surrogate): {show(value)}") from None
    if not value.isprintable():  # control, format and separator characters: an id is shown in texts and logs
        raise MessageError(f"{where} has a character that is not printable: {show(value)}")


def _real(where: str, value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise MessageError(f"{where} must be a real number, got {type(value).__name__}")
    try:
        out = float(value)
    except (OverflowError, ValueError, TypeError):
        raise MessageError(f"{where} is not representable as a float: {show(value)}") from None
    if not math.isfinite(out):
        raise MessageError(f"{where} is not finite: {out}")
    return out
