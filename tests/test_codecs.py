"""Message codecs (fp16, per-channel int8, sparse, sparse int8) and byte budgets: round trips, exact sizes,
hostile messages refused with specific errors, and property tests over the new header fields and payloads."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stamp_deploy.runtime.codecs import NAMES, get_codec, message_size
from stamp_deploy.runtime.compress import compress
from stamp_deploy.runtime.message import Message, MessageError, decode, encode, header_of

SHAPE = (1, 4, 8, 8)
CELLS = np.array([1, 5, 9, 30, 63])
META, BEV, IDX = "__metadata__", "protocol_bev", "cell_index"


def feature(seed=0, shape=SHAPE, dtype=np.float32) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal(shape) * 3 + 1).astype(dtype)


def message(f=None, **kw) -> Message:
    fields = dict(
        protocol_id="stamp-sim",
        protocol_version="1.0",
        group="g",
        sender="cav-1",
        timestamp=2.5,
        pose=(1.0, 2.0, 0.0, 0.0, 30.0, 0.0),
        feature=feature() if f is None else f,
    )
    fields.update(kw)
    return Message(**fields)


def wire(codec: str, f=None, cells=CELLS) -> bytes:
    return encode(message(f), codec, cells=cells if codec.startswith("sparse") else None)


def split(data: bytes) -> tuple[dict, bytes]:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def assemble(header: dict, payload: bytes) -> bytes:
    raw = json.dumps(header).encode()
    return len(raw).to_bytes(8, "little") + raw + payload


def mutate(data: bytes, path: list, value=None, delete=False) -> bytes:
    header, payload = split(data)
    obj = header
    for key in path[:-1]:
        obj = obj[key]
    if delete:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return assemble(header, payload)


def with_indices(data: bytes, indices, dtype="<u2") -> bytes:
    """The sparse message ``data`` with its cell indices replaced (same count)."""
    header, payload = split(data)
    start, end = header[IDX]["data_offsets"]
    return assemble(header, payload[:start] + np.asarray(indices, dtype).tobytes() + payload[end:])


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("codec", NAMES)
def test_every_codec_round_trips_and_loads_in_safetensors(codec):
    f = feature()
    data = wire(codec, f)
    out = decode(data)
    c = get_codec(codec)
    assert out.feature.shape == SHAPE and out.feature.dtype == c.out_dtype and not out.feature.flags.writeable
    assert (out.sender, out.timestamp, out.pose) == ("cav-1", 2.5, (1.0, 2.0, 0.0, 0.0, 30.0, 0.0))
    x, got = f.reshape(4, -1), out.feature.reshape(4, -1).astype(np.float64)
    sent = CELLS if c.sparse else np.arange(64)
    tol = {"F32": 0.0, "F16": 5e-3 * np.abs(x).max(), "I8": (x.max() - min(x.min(), 0)) / 255 / 2 + 1e-6}[c.values]
    assert np.abs(got[:, sent] - x[:, sent]).max() <= tol
    if c.sparse:
        rest = np.setdiff1d(np.arange(64), CELLS)
        fill = np.array(json.loads(split(data)[0][META]["fill"]))
        np.testing.assert_allclose(got[:, rest], np.broadcast_to(fill[:, None], (4, rest.size)), rtol=1e-3)
        np.testing.assert_allclose(fill, np.median(x, axis=1), rtol=1e-6)
    tensors = safetensors.numpy.load(data)
    assert set(tensors) == ({BEV, IDX} if c.sparse else {BEV})
    if c.sparse:
        np.testing.assert_array_equal(tensors[IDX], CELLS)
    info = header_of(data)
    assert info["codec"] == codec and info["bytes"] == len(data) and info["cells"] == (5 if c.sparse else 64)
    assert len(data) == message_size(c, SHAPE, cells=5 if c.sparse else None, header=info["header_bytes"])


def test_raw_messages_are_unchanged_by_the_codecs():
    m = message()
    assert encode(m) == encode(m, "fp32") and encode(message(feature(dtype=np.float16))) == encode(m, "fp16")
    assert split(encode(m))[0][META]["codec"] == "raw"


def test_int8_is_per_channel_and_keeps_zero_exact():
    f = np.zeros(SHAPE, np.float32)
    f[0, 0] = 100.0  # a wide channel must not coarsen the others
    f[0, 1, 0, :4] = [0.001, -0.002, 0.003, 0.0]
    f[0, 2] = 7.0  # a constant channel
    out = decode(encode(message(f), "int8")).feature
    assert out[0, 3].max() == 0 and out[0, 0].min() == 100.0
    np.testing.assert_allclose(out[0, 1, 0, :4], f[0, 1, 0, :4], atol=0.005 / 255 / 2 + 1e-9)
    np.testing.assert_allclose(out[0, 2], 7.0, rtol=1e-6)
    header = split(encode(message(f), "int8"))[0][META]
    assert len(json.loads(header["scale"])) == 4 and len(json.loads(header["zero_point"])) == 4


def test_sparse_edge_cases():
    empty = decode(wire("sparse-int8", cells=np.zeros(0, int)))
    assert empty.feature.shape == SHAPE and header_of(wire("sparse-int8", cells=[]))["cells"] == 0
    mask = np.zeros((8, 8), bool)
    mask.ravel()[CELLS] = True
    assert wire("sparse-fp16", cells=mask) == wire("sparse-fp16", cells=CELLS[::-1])  # a mask, any order
    big = feature(shape=(1, 1, 300, 300))  # 90,000 cells: indices no longer fit 16 bits
    data = encode(message(big), "sparse-fp32", cells=[0, 70000, 89999])
    assert split(data)[0][IDX]["dtype"] == "U32"
    assert decode(data).feature[0, 0].ravel()[70000] == big[0, 0].ravel()[70000]
    for cells, match in (([3, 3], "repeats cell 3"), ([64], r"cells must be in 0\.\.63"), ([-1], r"cells must be in")):
        with pytest.raises(MessageError, match=match):
            wire("sparse-fp32", cells=np.array(cells))
    with pytest.raises(MessageError, match="needs the cells"):
        encode(message(), "sparse-int8")
    with pytest.raises(MessageError, match="sends every cell"):
        encode(message(), "int8", cells=CELLS)
    with pytest.raises(MessageError, match="overflows float16"):
        encode(message(np.full(SHAPE, 1e5, np.float32)), "fp16")
    with pytest.raises(MessageError, match="unknown codec 'zstd'"):
        encode(message(), "zstd")


# --------------------------------------------------------------------------- budgets


def test_budget_picks_the_densest_encoding_that_fits():
    f = feature(shape=(1, 8, 32, 32))
    m = message(f)
    full = len(encode(m, "int8"))
    wire_full, enc = compress(m, "sparse-int8", budget=full)
    assert enc.codec == "int8" and enc.cells == 1024 and wire_full == encode(m, "int8")  # dense fits: sent dense
    last = 1025
    for budget in (full - 1, 6000, 3000, 1500):
        data, enc = compress(m, "sparse-int8", budget=budget)
        assert len(data) <= budget and enc.bytes == len(data) and enc.codec == "sparse-int8"
        assert enc.cells < last and decode(data).feature.shape == f.shape
        last = enc.cells
        # densest: one more cell would not fit
        per_cell = message_size(get_codec("sparse-int8"), f.shape, cells=1)
        assert len(data) + per_cell > budget - 16
    kept = np.flatnonzero(
        np.abs(decode(data).feature.reshape(8, -1) - np.median(f.reshape(8, -1), 1)[:, None]).sum(0) > 1e-3
    )
    dev = np.linalg.norm(f.reshape(8, -1) - np.median(f.reshape(8, -1), 1)[:, None], axis=0)
    assert dev[kept].min() >= np.sort(dev)[::-1][enc.cells - 1] - 1e-6  # the most salient cells were sent
    assert "budget 1,500" in enc.describe() and enc.threshold is not None
    data, enc = compress(m, "fp16", budget=3000)
    assert enc.codec == "sparse-fp16" and enc.requested == "fp16" and len(data) <= 3000
    _, enc = compress(m, "auto", budget=10**6)
    assert enc.codec == "fp32"
    _, enc = compress(m, "auto", budget=full)
    assert enc.codec == "int8"
    _, enc = compress(m, "auto", budget=3000)
    assert enc.codec == "sparse-int8"


def test_budget_threshold_and_confidence():
    f = feature(shape=(1, 4, 16, 16))
    conf = np.zeros((8, 8))
    conf[2, 3] = 1.0  # the sender's confidence on a coarser grid: cells (4..5, 6..7) of the protocol grid
    data, enc = compress(message(f), "sparse-fp32", threshold=0.5, confidence=conf)
    assert enc.cells == 4 and enc.score == "confidence"
    np.testing.assert_array_equal(safetensors.numpy.load(data)[IDX], [4 * 16 + 6, 4 * 16 + 7, 5 * 16 + 6, 5 * 16 + 7])
    _, enc = compress(message(f), "sparse-fp16", threshold=1e9)
    assert enc.cells == 0
    for kw, match in (
        (dict(codec="sparse-int8"), "needs a byte budget or a saliency threshold"),
        (dict(codec="sparse-int8", budget=100), "smaller than the smallest sparse-int8 message"),
        (dict(codec="auto"), "auto needs a byte budget"),
        (dict(codec="fp16", threshold=1.0), "needs a sparse codec"),
        (dict(codec="int8", budget=0), "positive number of bytes"),
        (dict(codec="lz4"), "unknown codec"),
        (dict(codec="sparse-fp16", threshold=1.0, confidence=np.full((2, 2), np.nan)), "finite"),
    ):
        with pytest.raises(MessageError, match=match):
            compress(message(f), **kw)


# --------------------------------------------------------------------------- hostile messages

INT8 = wire("int8")
SPARSE = wire("sparse-fp16")
SPARSE8 = wire("sparse-int8")


@pytest.mark.parametrize(
    "data, match",
    [
        # scales and zero points
        (mutate(INT8, [META, "scale"], "[0.1,0,0.1,0.1]"), r"'scale'\[1\] must be positive, got 0"),
        (mutate(INT8, [META, "scale"], "[0.1,-0.5,0.1,0.1]"), r"'scale'\[1\] must be positive"),
        (mutate(INT8, [META, "scale"], "[0.1,1e-50,0.1,0.1]"), r"'scale'\[1\] must be positive, got 0 \(as float32\)"),
        (mutate(INT8, [META, "scale"], "[0.1,NaN,0.1,0.1]"), "'scale' is not strict JSON: NaN is not a JSON value"),
        (mutate(INT8, [META, "scale"], "[0.1,1e999,0.1,0.1]"), r"'scale'\[1\] is not finite as a float32"),
        (mutate(INT8, [META, "scale"], "[0.1,1e37,0.1,0.1]"), r"'scale'\[1\] = 1e\+37 is too large"),
        (mutate(INT8, [META, "scale"], "[0.1,0.1,0.1]"), "'scale' has 3 numbers, the feature has 4 channels"),
        (mutate(INT8, [META, "scale"], '[0.1,"0.1",0.1,0.1]'), r"'scale'\[1\] must be a number, got a string"),
        (mutate(INT8, [META, "scale"], "0.1"), "'scale' must be a JSON array"),
        (mutate(INT8, [META, "zero_point"], "[0,200,0,0]"), r"'zero_point'\[1\] = 200 is outside -128\.\.127"),
        (mutate(INT8, [META, "zero_point"], "[0,1.5,0,0]"), r"'zero_point'\[1\] must be an integer, got 1\.5"),
        (mutate(INT8, [META, "zero_point"], "[0,true,0,0]"), r"'zero_point'\[1\] must be an integer, got True"),
        (mutate(INT8, [META, "zero_point"], "[0,0,0,0,0]"), "'zero_point' has 5 integers, the feature has 4 channels"),
        (mutate(SPARSE8, [META, "scale"], "[0,0.1,0.1,0.1]"), r"'scale'\[0\] must be positive"),
        (mutate(INT8, [META, "scale"], delete=True), r"metadata keys are wrong: missing \['scale'\]"),
        (mutate(wire("fp32"), [META, "scale"], "[1,1,1,1]"), r"metadata keys are wrong: unexpected \['scale'\]"),
        (mutate(INT8, [BEV, "dtype"], "F32"), "'protocol_bev' dtype must be 'I8', got 'F32'"),
        (mutate(wire("fp32"), [BEV, "dtype"], "I8"), "'protocol_bev' dtype must be 'F16' or 'F32', got 'I8'"),
        # fill
        (mutate(SPARSE, [META, "fill"], "[0,0,Infinity,0]"), "'fill' is not strict JSON: Infinity"),
        (mutate(SPARSE, [META, "fill"], "[0,0,1e39,0]"), r"'fill'\[2\] is not finite as a float32"),
        (mutate(SPARSE, [META, "fill"], "[0,0,70000,0]"), r"'fill'\[2\] = 70000.0 overflows float16"),
        (mutate(SPARSE, [META, "fill"], "[0,0,0]"), "'fill' has 3 numbers, the feature has 4 channels"),
        # cell indices
        (with_indices(SPARSE, [1, 5, 9, 30, 64]), r"cell_index\[4\] = 64 is outside the 8x8 grid \(64 cells\)"),
        (with_indices(SPARSE, [1, 5, 9, 30, 65535]), r"cell_index\[4\] = 65535 is outside"),
        (with_indices(SPARSE, [1, 5, 5, 30, 63]), r"cell_index repeats cell 5 \(positions 1 and 2\)"),
        (with_indices(SPARSE8, [1, 9, 5, 30, 63]), "strictly increasing: cell 9 at position 1 is followed by 5"),
        (mutate(SPARSE, [IDX, "dtype"], "U32"), "'cell_index' dtype must be 'U16' for a 8x8 grid, got 'U32'"),
        (mutate(SPARSE, [IDX, "dtype"], "I64"), "'cell_index' dtype must be 'U16' or 'U32', got 'I64'"),
        # counts that disagree with each other or the payload
        (mutate(SPARSE, [META, "cells"], "6"), r"shape must be \[1, C, cells\] = \[1, 4, 6\].*got \[1, 4, 5\]"),
        (mutate(SPARSE, [META, "cells"], "65"), "'cells' is 65, more than the 8x8 grid's 64 cells"),
        (mutate(SPARSE, [META, "cells"], "05"), "'cells' must be a decimal integer"),
        (mutate(SPARSE, [META, "cells"], "-1"), "'cells' must be a decimal integer"),
        (mutate(SPARSE, [BEV, "shape"], [1, 4, 4]), r"shape must be \[1, C, cells\] = \[1, 4, 5\]"),
        (mutate(SPARSE, [BEV, "shape"], [1, 3, 5]), r"shape must be \[1, C, cells\] = \[1, 4, 5\]"),
        (mutate(SPARSE, [IDX, "shape"], [4]), r"'cell_index' shape must be \[cells\] = \[5\], got \[4\]"),
        (mutate(SPARSE, [IDX, "data_offsets"], [0, 10]), r"'cell_index' data_offsets must be \[40, 50\]"),
        (mutate(SPARSE, [BEV, "data_offsets"], [10, 50]), r"'protocol_bev' data_offsets must be \[0, 40\]"),
        (mutate(SPARSE, [META, "grid"], "[1,4,8]"), "'grid' must have 4 dimensions"),
        (mutate(SPARSE, [META, "grid"], "[1,4,8,0]"), "'grid' dimensions must be positive"),
        (mutate(SPARSE, [META, "grid"], "[1,4,8,8"), "'grid' is not valid JSON"),
        (mutate(SPARSE, [IDX], delete=True), r"header keys are wrong: missing \['cell_index'\]"),
        (
            mutate(INT8, [IDX], {"dtype": "U16", "shape": [0], "data_offsets": [64, 64]}),
            r"header keys are wrong: unexpected \['cell_index'\]",
        ),
        (SPARSE[:-2], "payload is short"),
        (SPARSE + b"\0", "1 trailing bytes"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_hostile_messages_are_refused_with_specific_errors(data, match):
    with pytest.raises(MessageError, match=match):
        decode(data)


def test_a_small_sparse_message_cannot_make_the_receiver_allocate_a_huge_grid():
    data = mutate(SPARSE, [META, "grid"], "[1,4096,4096,4096]")
    tracemalloc.start()
    try:
        with pytest.raises(
            MessageError, match=r"decoded feature \[1, 4096, 4096, 4096\] float16 would need 137438953472 bytes"
        ):
            decode(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    with pytest.raises(MessageError, match="decoded feature .* float32 would need 1024 bytes, more than max_payload"):
        decode(INT8, max_payload=1000)  # 256 wire bytes, but 1024 decoded
    assert decode(INT8, expect_dtype="float32", expect_shape=SHAPE).feature.dtype == np.float32
    with pytest.raises(MessageError, match="feature dtype float16 does not match the expected float32"):
        decode(SPARSE, expect_dtype="float32")


# --------------------------------------------------------------------------- property tests


def decodes_or_refuses(data) -> None:
    try:
        msg = decode(data)
    except MessageError:
        return
    f = msg.feature
    assert f.dtype in (np.float16, np.float32) and f.ndim == 4 and not f.flags.writeable and np.isfinite(f).all()
    assert decode(encode(msg)) == msg


@st.composite
def sparse_messages(draw):
    codec = draw(st.sampled_from(NAMES))
    shape = (1, draw(st.integers(1, 5)), draw(st.integers(1, 9)), draw(st.integers(1, 9)))
    f = feature(draw(st.integers(0, 2**32 - 1)), shape) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    total = shape[2] * shape[3]
    cells = np.array(sorted(draw(st.sets(st.integers(0, total - 1), max_size=total))), dtype=np.int64)
    return codec, f, cells


@settings(max_examples=200, deadline=None)
@given(sparse_messages())
def test_random_messages_of_every_codec_round_trip(case):
    codec, f, cells = case
    c = get_codec(codec)
    data = encode(message(f), codec, cells=cells if c.sparse else None)
    out = decode(data)
    assert out.feature.shape == f.shape and out.feature.dtype == c.out_dtype
    assert len(data) == message_size(
        c, f.shape, cells=cells.size if c.sparse else None, header=header_of(data)["header_bytes"]
    )
    sent = cells if c.sparse else np.arange(f.shape[2] * f.shape[3])
    x, got = (
        f.reshape(f.shape[1], -1)[:, sent].astype(np.float64),
        out.feature.reshape(f.shape[1], -1)[:, sent].astype(np.float64),
    )
    if x.size:
        span = (np.maximum(x.max(1), 0) - np.minimum(x.min(1), 0))[:, None]
        tol = {"F32": 0.0, "F16": 1e-3 * np.abs(x) + 1e-7, "I8": span / 255 * 0.5 * 1.001 + 1e-12}[c.values]
        assert (np.abs(got - x) <= tol).all()
    decodes_or_refuses(data)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([SPARSE, SPARSE8]), st.lists(st.integers(0, 65535), min_size=5, max_size=5))
def test_any_cell_indices_decode_only_when_strictly_increasing_and_in_range(base, indices):
    data = with_indices(base, indices)
    ok = all(0 <= i < 64 for i in indices) and all(a < b for a, b in zip(indices, indices[1:]))
    if ok:
        decodes_or_refuses(data)
        assert decode(data).feature.shape == SHAPE
    else:
        with pytest.raises(MessageError, match="cell_index"):
            decode(data)


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([INT8, SPARSE8]),
    st.lists(
        st.one_of(st.floats(allow_nan=False), st.sampled_from([0.0, -0.0, 1e-50, 1e37, 1e39])), min_size=4, max_size=4
    ),
    st.lists(st.integers(-300, 300), min_size=4, max_size=4),
)
def test_any_scales_and_zero_points_decode_only_when_valid(base, scales, zeros):
    data = mutate(mutate(base, [META, "scale"], json.dumps(scales)), [META, "zero_point"], json.dumps(zeros))
    s32 = np.asarray(scales, np.float64)
    with np.errstate(over="ignore"):
        as32 = s32.astype(np.float32)
    ok = (
        np.isfinite(as32).all()
        and (as32 > 0).all()
        and (as32.astype(np.float64) * 255 <= np.finfo(np.float32).max).all()
        and all(-128 <= z <= 127 for z in zeros)
    )
    if ok:
        decodes_or_refuses(data)
    else:
        with pytest.raises(MessageError, match="'scale'|'zero_point'"):
            decode(data)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([SPARSE, SPARSE8]), st.integers(0, 70), st.integers(0, 70), st.integers(0, 70))
def test_counts_that_disagree_are_refused(base, cells, values, indices):
    header, payload = split(base)
    header[META]["cells"] = str(cells)
    header[BEV]["shape"][2] = values
    header[IDX]["shape"] = [indices]
    data = assemble(header, payload)
    if cells == values == indices == 5:
        assert decode(data) == decode(base)
    else:
        with pytest.raises(MessageError):
            decode(data)


CODEC_PATHS = [
    [META, "scale"],
    [META, "zero_point"],
    [META, "fill"],
    [META, "grid"],
    [META, "cells"],
    [IDX],
    [IDX, "dtype"],
    [IDX, "shape"],
    [IDX, "data_offsets"],
    [BEV, "shape"],
    [BEV, "dtype"],
]
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5),
    max_leaves=20,
)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(CODEC_PATHS),
    JSON | st.text(max_size=30) | st.lists(st.integers(-5, 70), max_size=6).map(json.dumps),
    st.booleans(),
)
def test_random_codec_header_fields_only_raise_message_error(path, value, delete):
    base = SPARSE8 if path[0] == IDX or path[-1] in ("grid", "cells", "fill") else INT8
    try:
        data = mutate(base, path, value, delete)
    except (KeyError, TypeError):
        return
    decodes_or_refuses(data)
