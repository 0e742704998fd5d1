"""Strict checks shared by the wire message and its codecs (numpy and the standard library only).

Everything here raises :class:`MessageError` (or returns); nothing else escapes,
whatever the input. :mod:`stamp_deploy.runtime.message` re-exports the error.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = [
    "MessageError",
    "MAX_DIM",
    "F32_MAX",
    "show",
    "json_type",
    "strict_json",
    "exact_keys",
    "check_shape",
    "check_finite",
    "tensor_entry",
    "json_numbers",
    "json_ints",
    "TENSOR_FIELDS",
]

MAX_DIM = 4096
TENSOR_FIELDS = ("dtype", "shape", "data_offsets")
F32_MAX = float(np.finfo(np.float32).max)


class MessageError(ValueError):
    """A message (or a :class:`Message` to encode) breaks the format; the text says what and where."""


def show(value: Any, limit: int = 80) -> str:
    """A short repr for error messages (input may be large or deeply nested)."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):
        return f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def json_type(value: Any) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(value), "a number" if isinstance(value, (int, float)) else type(value).__name__)


class _JsonRefused(Exception):
    pass


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise _JsonRefused(f"duplicate key {show(key)}")
        out[key] = value
    return out


def _no_constant(name: str) -> Any:
    raise _JsonRefused(f"{name} is not a JSON value")


def strict_json(text: str, where: str, **kw: Any) -> Any:
    """``json.loads`` refusing NaN/Infinity literals and duplicate keys; every failure a MessageError."""
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys, parse_constant=_no_constant, **kw)
    except _JsonRefused as e:
        raise MessageError(f"{where} is not strict JSON: {e}") from None
    except (ValueError, RecursionError) as e:  # JSONDecodeError, int digit limit, nesting too deep
        raise MessageError(f"{where} is not valid JSON: {e}") from None


def exact_keys(where: str, obj: dict, expected: tuple[str, ...]) -> None:
    missing = [k for k in expected if k not in obj]
    extra = sorted(k for k in obj if k not in expected)
    if missing or extra:
        parts = ([f"missing {missing}"] if missing else []) + ([f"unexpected {show(extra)}"] if extra else [])
        raise MessageError(f"{where} keys are wrong: {', '.join(parts)} (expected exactly {list(expected)})")


def check_shape(where: str, shape: Any) -> None:
    """``shape`` is ``[1, C, H, W]``: four JSON integers in 1..MAX_DIM, the batch exactly 1."""
    if not isinstance(shape, list):
        raise MessageError(f"{where} must be a list [1, C, H, W], got {json_type(shape)}")
    if len(shape) != 4:
        raise MessageError(f"{where} must have 4 dimensions [1, C, H, W], got {len(shape)}: {show(shape)}")
    for d in shape:
        if type(d) is not int:
            raise MessageError(f"{where} dimensions must be integers, got {show(d)} in {show(shape)}")
    if any(d <= 0 for d in shape):
        raise MessageError(f"{where} dimensions must be positive, got {show(shape)}")
    if shape[0] != 1:
        raise MessageError(f"{where} batch dimension must be 1, got {show(shape[0])}")
    if any(d > MAX_DIM for d in shape):
        raise MessageError(f"{where} dimensions must be at most {MAX_DIM}, got {show(shape)}")


def check_finite(where: str, feature: np.ndarray) -> None:
    if not np.isfinite(feature).all():
        nan = int(np.isnan(feature).sum())
        inf = int(np.isinf(feature).sum())
        raise MessageError(f"{where} has non-finite values: {nan} NaN, {inf} inf")


def tensor_entry(header: dict, key: str, tags: dict[str, np.dtype]) -> tuple[str, np.dtype, Any, Any]:
    """(dtype tag, numpy dtype, shape, data_offsets) of one tensor entry; the shape and offsets are checked by the caller."""
    entry = header[key]
    if not isinstance(entry, dict):
        raise MessageError(f"{key!r} must be a JSON object, got {json_type(entry)}")
    exact_keys(repr(key), entry, TENSOR_FIELDS)
    tag = entry["dtype"]
    if not isinstance(tag, str) or tag not in tags:
        allowed = " or ".join(repr(t) for t in tags)
        raise MessageError(f"{key!r} dtype must be {allowed}, got {show(tag)}")
    return tag, tags[tag], entry["shape"], entry["data_offsets"]


def json_numbers(meta: dict, key: str, count: int) -> np.ndarray:
    """Metadata ``key``: a JSON array of exactly ``count`` finite numbers, as float32 (each finite as float32)."""
    values = strict_json(meta[key], f"metadata {key!r}", parse_int=float)  # every number a float: no int overflow
    if not isinstance(values, list):
        raise MessageError(f"metadata {key!r} must be a JSON array of {count} numbers, got {json_type(values)}")
    if len(values) != count:
        raise MessageError(f"metadata {key!r} has {len(values)} numbers, the feature has {count} channels")
    for i, v in enumerate(values):
        if not isinstance(v, float):
            raise MessageError(f"metadata {key!r}[{i}] must be a number, got {json_type(v)}")
        if not math.isfinite(v) or abs(v) > F32_MAX:
            raise MessageError(f"metadata {key!r}[{i}] is not finite as a float32: {show(v)}")
    return np.asarray(values, dtype=np.float64).astype(np.float32)


def json_ints(meta: dict, key: str, count: int, lo: int, hi: int) -> np.ndarray:
    """Metadata ``key``: a JSON array of exactly ``count`` integers in ``lo..hi``."""
    values = strict_json(meta[key], f"metadata {key!r}")
    if not isinstance(values, list):
        raise MessageError(f"metadata {key!r} must be a JSON array of {count} integers, got {json_type(values)}")
    if len(values) != count:
        raise MessageError(f"metadata {key!r} has {len(values)} integers, the feature has {count} channels")
    for i, v in enumerate(values):
        if type(v) is not int:
            raise MessageError(f"metadata {key!r}[{i}] must be an integer, got {show(v)}")
        if not lo <= v <= hi:
            raise MessageError(f"metadata {key!r}[{i}] = {v} is outside {lo}..{hi}")
    return np.asarray(values, dtype=np.int32)
