"""PCD point cloud files: read binary or ascii (fields in any order), write binary or ascii PCD v0.7.

The encodings read and written are listed in ``docs/formats/opv2v.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...atomic import write_bytes
from .layout import OPV2VFormatError, _read_bytes

__all__ = ["read_pcd", "write_pcd"]

_MAX_HEADER_BYTES = 1 << 16

_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_COLUMNS = ("x", "y", "z", "intensity")  # the columns read_pcd returns, in order


@dataclass(frozen=True)
class _PcdLayout:
    """What a PCD header says about the data after it."""

    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    n_points: int
    data_kind: str  # "binary" or "ascii"
    index: dict[str, int]  # column name (x, y, z, intensity when present) -> field number


# --------------------------------------------------------------------------- header


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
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


def _header_n_points(path: Path, header: dict) -> int:
    if "POINTS" in header:
        pts = _header_ints(path, header, "POINTS")
        if len(pts) != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: POINTS must be one integer")
        return pts[0]
    if "WIDTH" in header and "HEIGHT" in header:
        w, h = _header_ints(path, header, "WIDTH"), _header_ints(path, header, "HEIGHT")
        if len(w) != 1 or len(h) != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: WIDTH and HEIGHT must be one integer each")
        return w[0] * h[0]
    raise OPV2VFormatError(f"{path}: bad PCD header: no POINTS line")


def _header_data_kind(path: Path, header: dict) -> str:
    data_kind = " ".join(header["DATA"]).lower()
    if data_kind == "binary_compressed":
        raise OPV2VFormatError(
            f"{path}: PCD 'DATA binary_compressed' is unsupported; re-save the cloud as binary or ascii"
        )
    if data_kind not in ("binary", "ascii"):
        raise OPV2VFormatError(f"{path}: bad PCD header: unknown DATA {data_kind!r}")
    return data_kind


def _column_index(path: Path, fields: list[str], counts: list[int]) -> dict[str, int]:
    index: dict[str, int] = {}
    for name in _COLUMNS:
        where = [i for i, f in enumerate(fields) if f == name]
        if len(where) > 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} given twice")
        if not where:
            if name != "intensity":
                raise OPV2VFormatError(f"{path}: bad PCD header: no {name!r} field (FIELDS {' '.join(fields)})")
            continue
        if counts[where[0]] != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} must have COUNT 1")
        index[name] = where[0]
    return index


def _pcd_layout(path: Path, header: dict) -> _PcdLayout:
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
    counts = _header_ints(path, header, "COUNT", nf) if "COUNT" in header else [1] * nf
    n_points = _header_n_points(path, header)
    data_kind = _header_data_kind(path, header)
    index = _column_index(path, fields, counts)
    return _PcdLayout(fields, sizes, types, counts, n_points, data_kind, index)


# --------------------------------------------------------------------------- data


def _binary_columns(path: Path, raw: bytes, offset: int, layout: _PcdLayout, out: np.ndarray) -> None:
    dtype_fields = []
    for i, (t, s, c) in enumerate(zip(layout.types, layout.sizes, layout.counts)):
        base = _PCD_TYPES.get((t, s))
        if base is None:
            raise OPV2VFormatError(f"{path}: bad PCD header: unsupported TYPE {t} with SIZE {s}")
        dtype_fields.append((f"f{i}", base) if c == 1 else (f"f{i}", base, (c,)))
    dtype = np.dtype(dtype_fields)
    n_points = layout.n_points
    need = n_points * dtype.itemsize
    have = len(raw) - offset
    if have < need:
        raise OPV2VFormatError(
            f"{path}: truncated PCD: POINTS {n_points} x {dtype.itemsize} bytes needs {need} bytes of data, "
            f"file has {have}"
        )
    records = np.frombuffer(raw, dtype=dtype, count=n_points, offset=offset)
    for col, name in enumerate(_COLUMNS):
        if name in layout.index:
            out[:, col] = records[f"f{layout.index[name]}"]


def _ascii_columns(path: Path, raw: bytes, offset: int, layout: _PcdLayout, out: np.ndarray) -> None:
    for t, s in zip(layout.types, layout.sizes):
        if (t, s) not in _PCD_TYPES:
            raise OPV2VFormatError(f"{path}: bad PCD header: unsupported TYPE {t} with SIZE {s}")
    try:
        tokens = raw[offset:].decode("ascii").split()
    except UnicodeDecodeError:
        raise OPV2VFormatError(f"{path}: malformed ascii PCD data: not ASCII text") from None
    n_points, counts = layout.n_points, layout.counts
    width = sum(counts)
    if len(tokens) < n_points * width:
        raise OPV2VFormatError(
            f"{path}: truncated PCD: POINTS {n_points} x {width} values needs {n_points * width} values, "
            f"file has {len(tokens)}"
        )
    if len(tokens) > n_points * width:
        raise OPV2VFormatError(
            f"{path}: malformed ascii PCD data: {len(tokens)} values for POINTS {n_points} x {width}"
        )
    try:
        table = np.array(tokens, dtype=np.float64).reshape(n_points, width)
    except ValueError:
        raise OPV2VFormatError(f"{path}: malformed ascii PCD data: non-numeric value") from None
    starts = np.cumsum([0] + counts[:-1])
    for col, name in enumerate(_COLUMNS):
        if name in layout.index:
            out[:, col] = table[:, starts[layout.index[name]]]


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

    Accepts ``DATA binary`` and ``DATA ascii`` with the fields in any order
    (extra fields are ignored, a missing intensity reads as zeros). Rows with a
    non-finite x, y or z are dropped. Raises :class:`OPV2VFormatError` naming
    the file for a missing file, a bad header, truncated data or
    ``binary_compressed`` data (unsupported).
    """
    path = Path(path)
    raw = _read_bytes(path, "point cloud file")
    header, offset = _pcd_header(path, raw)
    layout = _pcd_layout(path, header)
    out = np.zeros((layout.n_points, 4), dtype=np.float32)
    columns = _binary_columns if layout.data_kind == "binary" else _ascii_columns
    columns(path, raw, offset, layout, out)
    return _finite_rows(out)


# --------------------------------------------------------------------------- writing


def _pcd_bytes(points: np.ndarray, data: str = "binary") -> bytes:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    n = len(pts)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        "FIELDS x y z intensity\n"
        "SIZE 4 4 4 4\n"
        "TYPE F F F F\n"
        "COUNT 1 1 1 1\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        f"DATA {data}\n"
    ).encode("ascii")
    if data == "binary":
        return header + np.ascontiguousarray(pts, dtype="<f4").tobytes()
    if data == "ascii":
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts.tolist())
        return header + body.encode("ascii")
    raise ValueError(f"PCD data must be 'binary' or 'ascii', got {data!r}")


def write_pcd(path, points: np.ndarray, data: str = "binary") -> None:
    """Write ``(N, 4)`` (or ``(N, 3)``) points as a PCD v0.7 file, atomically.

    ``data`` is ``"binary"`` (default, exact float32) or ``"ascii"`` (9
    significant digits, which also round-trips float32 exactly).
    """
    write_bytes(Path(path), _pcd_bytes(points, data))
