"""PCD point cloud files through ``pypcd4``: read ascii, binary and binary_compressed; write binary (or the others).

The header is checked here, so that every problem is an :class:`OPV2VFormatError`
naming the file and what is wrong; the data are decoded and encoded by
``pypcd4``. The encodings read and written are listed in ``docs/formats/opv2v.md``.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
from pydantic import ValidationError
from pypcd4 import Encoding, MetaData, PointCloud
from pypcd4.pypcd4 import PCD_TYPE_TO_NUMPY_TYPE

from ...atomic import write_bytes
from .layout import OPV2VFormatError, _read_bytes

__all__ = ["read_pcd", "write_pcd"]

_MAX_HEADER_BYTES = 1 << 16
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_COLUMNS = ("x", "y", "z", "intensity")  # the columns read_pcd returns, in order
_ENCODINGS = ("binary", "binary_compressed", "ascii")


# --------------------------------------------------------------------------- header


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The header's lines as ``KEY -> values`` up to ``DATA``, and the offset of the data after it."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0 or nl > _MAX_HEADER_BYTES:
            raise OPV2VFormatError(f"{path}: bad PCD header: no DATA line")
        try:
            line = raw[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise OPV2VFormatError(f"{path}: bad PCD header: not ASCII text (not a .pcd file?)") from None
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key not in _PCD_KEYS:
            raise OPV2VFormatError(f"{path}: bad PCD header: unknown line {line[:60]!r}")
        if key in header:
            raise OPV2VFormatError(f"{path}: bad PCD header: {key} given twice")
        header[key] = values
    return header, pos


def _header_ints(path: Path, header: dict, key: str, n: int | None = None) -> list[int]:
    values = header[key]
    try:
        ints = [int(v) for v in values]
    except ValueError:
        raise OPV2VFormatError(f"{path}: bad PCD header: {key} must be integers, got {' '.join(values)!r}") from None
    if n is not None and len(ints) != n:
        raise OPV2VFormatError(f"{path}: bad PCD header: {key} has {len(ints)} entries for {n} FIELDS")
    if any(i < 0 for i in ints):
        raise OPV2VFormatError(f"{path}: bad PCD header: negative {key}")
    return ints


def _one_int(path: Path, header: dict, key: str) -> int:
    values = _header_ints(path, header, key)
    if len(values) != 1:
        raise OPV2VFormatError(f"{path}: bad PCD header: {key} must be one integer")
    return values[0]


def _header_shape(path: Path, header: dict) -> tuple[int, int, int]:
    """``(points, width, height)``; a missing POINTS is WIDTH x HEIGHT, a missing WIDTH is POINTS x 1."""
    if "POINTS" not in header and not ("WIDTH" in header and "HEIGHT" in header):
        raise OPV2VFormatError(f"{path}: bad PCD header: no POINTS line")
    height = _one_int(path, header, "HEIGHT") if "HEIGHT" in header else 1
    width = _one_int(path, header, "WIDTH") if "WIDTH" in header else None
    points = _one_int(path, header, "POINTS") if "POINTS" in header else width * height
    if width is None:
        width, height = points, 1
    return points, width, height


def _header_data_kind(path: Path, header: dict) -> str:
    data_kind = " ".join(header["DATA"]).lower()
    if data_kind not in _ENCODINGS:
        expected = ", ".join(_ENCODINGS)
        raise OPV2VFormatError(f"{path}: bad PCD header: unknown DATA {data_kind!r} (expected one of {expected})")
    return data_kind


def _field_names(path: Path, fields: list[str], counts: list[int]) -> list[str]:
    """The names handed to pypcd4: x, y, z and intensity as they are, every other field ``f<i>`` (ignored)."""
    for name in _COLUMNS:
        where = [i for i, f in enumerate(fields) if f == name]
        if len(where) > 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} given twice")
        if not where and name != "intensity":
            raise OPV2VFormatError(f"{path}: bad PCD header: no {name!r} field (FIELDS {' '.join(fields)})")
        if where and counts[where[0]] != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} must have COUNT 1")
    return [f if f in _COLUMNS else f"f{i}" for i, f in enumerate(fields)]


def _pcd_metadata(path: Path, header: dict) -> MetaData:
    """The header as pypcd4's :class:`MetaData` (missing COUNT is 1 per field, missing WIDTH is POINTS)."""
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise OPV2VFormatError(f"{path}: bad PCD header: no {key} line")
    fields = [f.lower() for f in header["FIELDS"]]
    nf = len(fields)
    if nf == 0:
        raise OPV2VFormatError(f"{path}: bad PCD header: empty FIELDS")
    sizes = _header_ints(path, header, "SIZE", nf)
    types = [t.upper() for t in header["TYPE"]]
    if len(types) != nf:
        raise OPV2VFormatError(f"{path}: bad PCD header: TYPE has {len(types)} entries for {nf} FIELDS")
    for t, s in zip(types, sizes):
        if (t, s) not in PCD_TYPE_TO_NUMPY_TYPE:
            raise OPV2VFormatError(f"{path}: bad PCD header: unsupported TYPE {t} with SIZE {s}")
    counts = _header_ints(path, header, "COUNT", nf) if "COUNT" in header else [1] * nf
    if 0 in counts:
        raise OPV2VFormatError(f"{path}: bad PCD header: COUNT 0")
    points, width, height = _header_shape(path, header)
    names = _field_names(path, fields, counts)
    data = _header_data_kind(path, header)
    try:
        return MetaData(
            fields=names,
            size=sizes,
            type=types,
            count=counts,
            points=points,
            width=width,
            height=height,
            data=Encoding(data),
        )
    except ValidationError as exc:
        detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise OPV2VFormatError(f"{path}: bad PCD header: {detail}") from None


# --------------------------------------------------------------------------- data


def _truncated(path: Path, what: str, need: int, have: int, unit: str = "bytes") -> OPV2VFormatError:
    return OPV2VFormatError(f"{path}: truncated PCD: {what} needs {need} {unit}, the file has {have}")


def _ascii_body(path: Path, body: memoryview, meta: MetaData) -> bytes:
    """The ascii rows, checked against POINTS and COUNT, one space between values (any whitespace is read)."""
    try:
        text = str(body, "ascii")
    except UnicodeDecodeError:
        raise OPV2VFormatError(f"{path}: malformed ascii PCD data: not ASCII text") from None
    rows = [r for r in (line.split() for line in text.splitlines()) if r]
    width = sum(meta.count)
    need, have = meta.points * width, sum(len(r) for r in rows)
    if have < need:
        raise _truncated(path, f"POINTS {meta.points} x {width} values", need, have, "values")
    if have > need or len(rows) != meta.points:
        raise OPV2VFormatError(
            f"{path}: malformed ascii PCD data: {len(rows)} rows of {have} values for POINTS {meta.points} x {width}"
        )
    return "".join(" ".join(r) + "\n" for r in rows).encode("ascii")


def _compressed_sizes(path: Path, body: memoryview, need: int) -> None:
    """binary_compressed data: uint32 compressed size, uint32 uncompressed size, then that many LZF bytes."""
    if len(body) < 8:
        raise _truncated(path, "binary_compressed data (two uint32 sizes first)", 8, len(body))
    compressed, uncompressed = struct.unpack("<II", body[:8])
    if uncompressed != need:
        raise OPV2VFormatError(
            f"{path}: malformed binary_compressed PCD data: {uncompressed} uncompressed bytes, "
            f"the header's fields and POINTS need {need}"
        )
    if len(body) - 8 < compressed:
        raise _truncated(path, "binary_compressed data", compressed, len(body) - 8, "compressed bytes")


def _checked_body(path: Path, body: memoryview, meta: MetaData) -> bytes | memoryview:
    """The data after the header, once their size agrees with the header (pypcd4 does not check it)."""
    if meta.data == Encoding.ASCII:
        return _ascii_body(path, body, meta)
    itemsize = meta.build_dtype().itemsize
    need = meta.points * itemsize
    if meta.points == 0:
        return b""
    if meta.data == Encoding.BINARY:
        if len(body) < need:
            raise _truncated(path, f"POINTS {meta.points} x {itemsize} bytes", need, len(body))
        return body[:need]
    _compressed_sizes(path, body, need)
    return body


def _decode(path: Path, body: bytes | memoryview, meta: MetaData) -> np.ndarray:
    """pypcd4's decoding of ``body`` as ``(N, 4)`` float32 ``x, y, z, intensity`` (no intensity: zeros)."""
    stream = io.BytesIO(meta.compose_header().encode("ascii") + body)
    try:
        records = PointCloud.from_fileobj(stream).pc_data  # type: ignore[arg-type]  # any binary stream
    except Exception as exc:  # pypcd4, numpy and lzf raise many kinds for corrupt data
        detail = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise OPV2VFormatError(f"{path}: malformed {meta.data.value} PCD data: {detail}") from None
    out = np.zeros((meta.points, 4), dtype=np.float32)
    for col, name in enumerate(_COLUMNS):
        if name in meta.fields:
            out[:, col] = np.reshape(records[name], -1)  # one ascii row decodes as a 0-d record
    return out


def _finite_rows(out: np.ndarray) -> np.ndarray:
    """Drop rows with a non-finite x, y or z; a non-finite intensity becomes 0."""
    keep = np.isfinite(out[:, :3]).all(axis=1)
    if not keep.all():
        out = out[keep]
    bad_i = ~np.isfinite(out[:, 3])
    if bad_i.any():
        out[bad_i, 3] = 0.0
    return out


def read_pcd(path) -> np.ndarray:
    """Read a ``.pcd`` point cloud as ``(N, 4)`` float32 ``x, y, z, intensity``.

    Accepts ``DATA ascii``, ``binary`` and ``binary_compressed`` (decoded by
    ``pypcd4``) with the fields in any order (extra fields are ignored, a
    missing intensity reads as zeros). Rows with a non-finite x, y or z are
    dropped. Raises :class:`OPV2VFormatError` naming the file for a missing
    file, a bad header (no x, y or z field among them), truncated or malformed
    data.
    """
    path = Path(path)
    raw = _read_bytes(path, "point cloud file")
    header, offset = _pcd_header(path, raw)
    meta = _pcd_metadata(path, header)
    body = _checked_body(path, memoryview(raw)[offset:], meta)  # a view: the data are copied once, for pypcd4
    return _finite_rows(_decode(path, body, meta))


# --------------------------------------------------------------------------- writing


def _pcd_bytes(points: np.ndarray, data: str = "binary") -> bytes:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    if data not in _ENCODINGS:
        raise ValueError(f"PCD data must be one of {', '.join(map(repr, _ENCODINGS))}, got {data!r}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    buf = io.BytesIO()
    PointCloud.from_xyzi_points(pts).save(buf, encoding=Encoding(data))
    buf.truncate()  # where LZF cannot shrink the data pypcd4 rewrites the file as binary from the start
    return buf.getvalue()


def write_pcd(path, points: np.ndarray, data: str = "binary") -> None:
    """Write ``(N, 4)`` (or ``(N, 3)``) points as a PCD v0.7 file with ``pypcd4``, atomically.

    Fields ``x y z intensity``, float32. ``data`` is ``"binary"`` (default,
    what the OPV2V writer uses), ``"binary_compressed"`` (LZF, as PCL writes
    it; both exact) or ``"ascii"`` (pypcd4 prints 10 decimal places, so a
    value is exact only to 1e-10).
    """
    write_bytes(Path(path), _pcd_bytes(points, data))
