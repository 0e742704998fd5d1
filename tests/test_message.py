"""The wire message: round trips, safetensors compatibility, strict refusals, and fuzzing."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stamp_deploy.runtime.message import (
    MAX_HEADER_BYTES,
    MESSAGE_VERSION,
    Message,
    MessageError,
    decode,
    encode,
)

SHAPE = (1, 4, 8, 8)


def make_message(dtype="float16", seed=0, **overrides) -> Message:
    rng = np.random.default_rng(seed)
    fields = dict(
        protocol_id="stamp-bev",
        protocol_version="1.2.0",
        group="intersection-7",
        sender="veh-042",
        timestamp=1712345678.123456,
        pose=(12.5, -3.25, 1.8, 0.0, 91.5, -0.5),
        feature=rng.standard_normal(SHAPE).astype(dtype),
    )
    fields.update(overrides)
    return Message(**fields)


def split(data: bytes) -> tuple[dict, bytes]:
    """A message's header (as JSON) and tensor bytes."""
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def assemble(header: dict | bytes, payload: bytes) -> bytes:
    """Wire bytes from a header (dict, dumped as JSON, or raw bytes) and tensor bytes."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return len(raw).to_bytes(8, "little") + raw + payload


VALID16 = encode(make_message("float16"))
VALID32 = encode(make_message("float32", seed=1))


def assert_valid(msg: Message) -> None:
    """What decode() promises of every message it returns."""
    assert isinstance(msg, Message)
    f = msg.feature
    assert f.dtype in (np.float16, np.float32) and f.ndim == 4 and f.shape[0] == 1
    assert not f.flags.writeable and np.isfinite(f).all()
    assert isinstance(msg.timestamp, float) and math.isfinite(msg.timestamp)
    assert len(msg.pose) == 6 and all(isinstance(v, float) and math.isfinite(v) for v in msg.pose)
    for name in ("protocol_id", "protocol_version", "group", "sender"):
        assert 1 <= len(getattr(msg, name)) <= 256
    assert decode(encode(msg)) == msg  # and it re-encodes to the same message


# --------------------------------------------------------------------------- round trip and layout


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_round_trip_is_exact(dtype):
    msg = make_message(dtype)
    out = decode(encode(msg))
    assert out == msg
    assert out.feature.dtype == np.dtype(dtype) and out.feature.shape == SHAPE
    assert out.feature.tobytes() == msg.feature.tobytes()
    assert (out.protocol_id, out.protocol_version, out.group, out.sender) == (
        "stamp-bev",
        "1.2.0",
        "intersection-7",
        "veh-042",
    )
    assert out.timestamp == 1712345678.123456 and out.pose == (12.5, -3.25, 1.8, 0.0, 91.5, -0.5)
    assert not out.feature.flags.writeable


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_readable_by_safetensors(dtype):
    msg = make_message(dtype, sender="véhicule-ü")
    data = encode(msg)
    tensors = safetensors.numpy.load(data)
    assert list(tensors) == ["protocol_bev"]
    assert tensors["protocol_bev"].dtype == np.dtype(dtype)
    np.testing.assert_array_equal(tensors["protocol_bev"], msg.feature)
    meta = split(data)[0]["__metadata__"]
    assert meta["format"] == "stamp-message" and meta["version"] == str(MESSAGE_VERSION) and meta["codec"] == "raw"
    assert meta["sender"] == "véhicule-ü" and json.loads(meta["pose"]) == list(msg.pose)
    assert float(meta["timestamp"]) == msg.timestamp


def test_layout_prefix_header_and_alignment():
    data = VALID16
    n = int.from_bytes(data[:8], "little")
    assert (8 + n) % 8 == 0  # tensor aligned
    header, payload = split(data)
    assert set(header) == {"__metadata__", "protocol_bev"}
    assert header["protocol_bev"] == {"dtype": "F16", "shape": list(SHAPE), "data_offsets": [0, 512]}
    assert len(data) == 8 + n + 512 and payload == make_message("float16").feature.astype("<f2").tobytes()


def test_header_padding_and_key_order_are_free():
    header, payload = split(VALID32)
    reordered = {"protocol_bev": header["protocol_bev"], "__metadata__": dict(reversed(header["__metadata__"].items()))}
    raw = json.dumps(reordered, indent=1).encode() + b" " * 13
    assert decode(assemble(raw, payload)) == decode(VALID32)


def test_encode_accepts_non_contiguous_and_big_endian_features():
    base = make_message("float32")
    strided = np.asfortranarray(base.feature)
    for feature in (strided, base.feature.astype(">f4"), base.feature[:, :, ::-1, :]):
        out = decode(encode(make_message(feature=feature)))
        np.testing.assert_array_equal(out.feature, feature)
        assert out.feature.dtype == np.float32 and out.feature.dtype.isnative


def test_zero_copy_for_bytes_and_copy_for_writable_buffers():
    out = decode(VALID16)
    assert not out.feature.flags.writeable
    with pytest.raises(ValueError):
        out.feature[0, 0, 0, 0] = 1
    buf = bytearray(VALID16)
    out = decode(buf)
    before = out.feature.copy()
    buf[-2:] = b"\x00\x7c"  # +inf in float16: must not leak into the decoded message
    np.testing.assert_array_equal(out.feature, before)
    assert decode(memoryview(VALID16)) == decode(VALID16)


def test_message_equality_compares_bits():
    a = make_message("float32", feature=np.zeros(SHAPE, np.float32))
    b = make_message("float32", feature=-np.zeros(SHAPE, np.float32))
    assert a != b and a == make_message("float32", feature=np.zeros(SHAPE, np.float32))
    assert a != make_message("float16", feature=np.zeros(SHAPE, np.float16))
    assert "float32 array (1, 4, 8, 8)" in repr(a)


def test_module_imports_no_torch_safetensors_or_onnxruntime():
    code = (
        "import sys, stamp_deploy.runtime.message; "
        "bad = {'torch', 'safetensors', 'onnxruntime'} & set(sys.modules); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- encode refusals


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(feature=np.zeros(SHAPE, np.float64)), "float16 or float32"),
        (dict(feature=np.zeros(SHAPE, np.int8)), "float16 or float32"),
        (dict(feature=[[[[0.0]]]]), "numpy array"),
        (dict(feature=np.zeros((4, 8, 8), np.float16)), "4 dimensions"),
        (dict(feature=np.zeros((2, 4, 8, 8), np.float16)), "batch"),
        (dict(feature=np.zeros((1, 0, 8, 8), np.float16)), "positive"),
        (dict(feature=np.zeros((1, 1, 1, 4097), np.float16)), "at most 4096"),
        (dict(feature=np.full(SHAPE, np.nan, np.float16)), "NaN"),
        (dict(feature=np.full(SHAPE, np.inf, np.float32)), "inf"),
        (dict(sender=""), "sender must not be empty"),
        (dict(group="g" * 257), "group is 257 characters"),
        (dict(sender="cav-7\x1b[2J"), "sender has a character that is not printable"),
        (dict(sender="cav\u202e7"), "sender has a character that is not printable"),
        (dict(protocol_id=7), "protocol_id must be a string"),
        (dict(sender="\ud800"), "lone surrogate"),
        (dict(timestamp=math.nan), "timestamp is not finite"),
        (dict(timestamp=math.inf), "timestamp is not finite"),
        (dict(timestamp="1.0"), "timestamp must be a real number"),
        (dict(timestamp=True), "timestamp must be a real number"),
        (dict(pose=(0.0,) * 5), "6 numbers"),
        (dict(pose=(0.0, 0.0, 0.0, 0.0, math.inf, 0.0)), r"pose\[4\] is not finite"),
        (dict(pose=None), "pose must be a sequence"),
    ],
)
def test_encode_refuses_invalid_messages(overrides, match):
    with pytest.raises(MessageError, match=match):
        encode(make_message(**overrides))


def test_encode_refuses_non_messages():
    with pytest.raises(MessageError, match="expects a Message"):
        encode(b"hello")


def test_encode_accepts_numpy_scalars_and_ints():
    msg = make_message(timestamp=np.float64(3.5), pose=np.array([1, 2, 3, 4, 5, 6], np.int64))
    out = decode(encode(msg))
    assert out.timestamp == 3.5 and out.pose == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


# --------------------------------------------------------------------------- decode refusals


def test_truncated_length_prefix():
    for data in (b"", b"\x01", VALID16[:7]):
        with pytest.raises(MessageError, match="too short for the 8-byte header length"):
            decode(data)


def test_header_length_larger_than_data():
    with pytest.raises(MessageError, match="header length 1000 is larger than the 2 bytes"):
        decode((1000).to_bytes(8, "little") + b"{}")
    with pytest.raises(MessageError, match="larger than"):
        decode(VALID16[: len(VALID16) - 600])


def test_header_length_over_the_limit():
    with pytest.raises(MessageError, match="exceeds MAX_HEADER_BYTES"):
        decode((MAX_HEADER_BYTES + 1).to_bytes(8, "little") + b" " * (MAX_HEADER_BYTES + 1))
    with pytest.raises(MessageError, match="exceeds MAX_HEADER_BYTES"):
        decode(b"\xff" * 8 + b"{}")  # 2**64 - 1


@pytest.mark.parametrize(
    "raw, match",
    [
        (b"", "header is empty"),
        (b"    ", "must start with '{'"),
        (b"hello world", "must start with '{'"),
        (b" {}", "must start with '{'"),
        (b"\xef\xbb\xbf{}", "must start with '{'"),  # a UTF-8 byte-order mark
        (b"[1, 2]", "must start with '{'"),
        (b'{"a": 1}\n', "must end with '}'"),
        (b'{"a": 1} x', "must end with '}'"),
        (b'{"a": }', "header is not valid JSON"),
        (b'{"a": 1}{"b": 2}', "header is not valid JSON"),
        (b'{"a": "\xff\xfe"}', "header is not valid UTF-8"),
        (b'{"a": "\xed\xa0\x80"}', "header is not valid UTF-8"),  # an encoded surrogate
        (b'{"a": NaN}', "NaN is not a JSON value"),
        (b'{"a": -Infinity}', "-Infinity is not a JSON value"),
        (b'{"a": 1, "a": 2}', "duplicate key 'a'"),
        (b'{"a": {"b": 1, "b": 1}}', "duplicate key 'b'"),
        (b'{"a": ' + b"[" * 30000 + b"]" * 30000 + b"}", "header is not valid JSON"),
        (b'{"a": ' + b"9" * 5000 + b"}", "header is not valid JSON"),
    ],
)
def test_malformed_header(raw, match):
    with pytest.raises(MessageError, match=match):
        decode(assemble(raw, b""))


def mutate_header(data: bytes, edit) -> bytes:
    header, payload = split(data)
    edit(header)
    return assemble(header, payload)


def _set(path, value):
    def edit(header):
        obj = header
        for key in path[:-1]:
            obj = obj[key]
        obj[path[-1]] = value

    return edit


def _delete(path):
    def edit(header):
        obj = header
        for key in path[:-1]:
            obj = obj[key]
        del obj[path[-1]]

    return edit


META = "__metadata__"
BEV = "protocol_bev"


@pytest.mark.parametrize(
    "edit, match",
    [
        # top level
        (_delete([META]), "no '__metadata__'"),
        (_delete([BEV]), r"header keys are wrong: missing \['protocol_bev'\]"),
        (_set(["extra"], 1), r"header keys are wrong: unexpected \['extra'\]"),
        (_set([META], ["format"]), "'__metadata__' must be a JSON object, got an array"),
        (_set([BEV], "x"), "'protocol_bev' must be a JSON object, got a string"),
        # metadata
        (_set([META, "timestamp"], 1.5), "metadata 'timestamp' must be a string, got a number"),
        (_delete([META, "format"]), "metadata has no 'format'"),
        (_set([META, "format"], "gguf"), "metadata 'format' must be 'stamp-message', got 'gguf'"),
        (_delete([META, "version"]), "metadata has no 'version'"),
        (_set([META, "version"], "2"), "unknown message version '2'"),
        (_set([META, "version"], "1.0"), "unknown message version '1.0'"),
        (_delete([META, "codec"]), "metadata has no 'codec'"),
        (_set([META, "codec"], "zstd"), "unknown codec 'zstd'"),
        (_set([META, "codec"], "int8"), r"metadata keys are wrong: missing \['scale', 'zero_point'\]"),
        (_delete([META, "sender"]), r"metadata keys are wrong: missing \['sender'\]"),
        (_set([META, "priority"], "high"), r"metadata keys are wrong: unexpected \['priority'\]"),
        (_set([META, "sender"], ""), "metadata 'sender' must not be empty"),
        (_set([META, "group"], "g" * 257), "metadata 'group' is 257 characters"),
        (_set([META, "protocol_id"], "\ud800"), "lone surrogate"),
        # timestamp
        (_set([META, "timestamp"], "nan"), "'timestamp' must be a decimal number"),
        (_set([META, "timestamp"], "inf"), "'timestamp' must be a decimal number"),
        (_set([META, "timestamp"], "1e999"), "'timestamp' is not finite"),
        (_set([META, "timestamp"], "-1e400"), "'timestamp' is not finite"),
        (_set([META, "timestamp"], "1_000.5"), "'timestamp' must be a decimal number"),
        (_set([META, "timestamp"], " 1.5"), "'timestamp' must be a decimal number"),
        (_set([META, "timestamp"], ""), "'timestamp' must be a decimal number"),
        # pose
        (_set([META, "pose"], "[0, 0, 0, 0, 0]"), "'pose' must have 6 numbers.*got 5"),
        (_set([META, "pose"], "[0, 0, 0, 0, 0, 0, 0]"), "'pose' must have 6 numbers.*got 7"),
        (_set([META, "pose"], "0,0,0,0,0,0"), "'pose' is not valid JSON"),
        (_set([META, "pose"], '{"x": 0}'), "'pose' must be a JSON array"),
        (_set([META, "pose"], "[0, 0, 0, 0, NaN, 0]"), "'pose' is not strict JSON: NaN"),
        (_set([META, "pose"], "[0, 0, 0, 0, 1e999, 0]"), r"'pose'\[4\] is not finite"),
        (_set([META, "pose"], "[0, 0, 0, 0, 1" + "0" * 400 + ", 0]"), r"'pose'\[4\] is not finite"),
        (_set([META, "pose"], '[0, 0, "0", 0, 0, 0]'), r"'pose'\[2\] must be a number, got a string"),
        (_set([META, "pose"], "[0, 0, true, 0, 0, 0]"), r"'pose'\[2\] must be a number, got a boolean"),
        # the tensor entry
        (_delete([BEV, "dtype"]), r"'protocol_bev' keys are wrong: missing \['dtype'\]"),
        (_set([BEV, "offset"], 0), r"'protocol_bev' keys are wrong: unexpected \['offset'\]"),
        (_set([BEV, "dtype"], "F64"), "dtype must be 'F16' or 'F32', got 'F64'"),
        (_set([BEV, "dtype"], "BF16"), "dtype must be 'F16' or 'F32', got 'BF16'"),
        (_set([BEV, "dtype"], 16), "dtype must be 'F16' or 'F32', got 16"),
        (_set([BEV, "shape"], [1, 4, 64]), r"must have 4 dimensions \[1, C, H, W\], got 3"),
        (_set([BEV, "shape"], [1, 1, 4, 8, 8]), "must have 4 dimensions"),
        (_set([BEV, "shape"], "1x4x8x8"), "shape must be a list"),
        (_set([BEV, "shape"], [1, 0, 8, 8]), "dimensions must be positive"),
        (_set([BEV, "shape"], [1, -4, -8, 8]), "dimensions must be positive"),
        (_set([BEV, "shape"], [2, 2, 8, 8]), "batch dimension must be 1, got 2"),
        (_set([BEV, "shape"], [1, 4.0, 8, 8]), "dimensions must be integers, got 4.0"),
        (_set([BEV, "shape"], [1, True, 8, 8]), "dimensions must be integers, got True"),
        (_set([BEV, "shape"], [1, 1, 1, 4097]), "dimensions must be at most 4096"),
        (_set([BEV, "shape"], [1, 4, 8, 8 * 10**30]), "dimensions must be at most 4096"),
        (_set([BEV, "data_offsets"], [0, 511]), r"data_offsets must be \[0, 512\].*got \[0, 511\]"),
        (_set([BEV, "data_offsets"], [8, 520]), r"data_offsets must be \[0, 512\]"),
        (_set([BEV, "data_offsets"], [0]), r"data_offsets must be \[0, 512\]"),
        (_set([BEV, "data_offsets"], [0, 512.0]), r"data_offsets must be \[0, 512\]"),
        (_set([BEV, "data_offsets"], None), r"data_offsets must be \[0, 512\]"),
    ],
)
def test_invalid_header_fields(edit, match):
    with pytest.raises(MessageError, match=match):
        decode(mutate_header(VALID16, edit))


def test_huge_shape_fails_fast_without_allocating():
    shape = [1, 4096, 4096, 4096]
    nbytes = 4096**3 * 4
    data = mutate_header(VALID32, lambda h: h[BEV].update(shape=shape, data_offsets=[0, nbytes]))
    tracemalloc.start()
    try:
        with pytest.raises(MessageError, match=rf"would need {nbytes} bytes, more than max_payload"):
            decode(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20


def test_max_payload_is_honoured():
    with pytest.raises(MessageError, match=r"would need 1024 bytes, more than max_payload \(1000\)"):
        decode(VALID32, max_payload=1000)
    assert decode(VALID32, max_payload=1024) == decode(VALID32)


def test_trailing_bytes():
    with pytest.raises(MessageError, match="1 trailing bytes after the 512-byte tensor"):
        decode(VALID16 + b"\x00")


def test_short_payload():
    with pytest.raises(MessageError, match="payload is short: 510 bytes after the header, the tensor needs 512"):
        decode(VALID16[:-2])
    header, _ = split(VALID16)
    with pytest.raises(MessageError, match="payload is short: 0 bytes"):
        decode(assemble(header, b""))


@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize(
    "value, match", [(np.nan, "1 NaN, 0 inf"), (np.inf, "0 NaN, 1 inf"), (-np.inf, "0 NaN, 1 inf")]
)
def test_non_finite_values_in_data(dtype, value, match):
    header, payload = split(encode(make_message(dtype)))
    values = np.frombuffer(payload, np.dtype(dtype).newbyteorder("<")).copy()
    values[17] = value
    with pytest.raises(MessageError, match=f"feature has non-finite values: {match}"):
        decode(assemble(header, values.tobytes()))


def test_expect_shape_and_dtype():
    assert decode(VALID16, expect_shape=SHAPE, expect_dtype="float16") == decode(VALID16)
    assert decode(VALID16, expect_shape=[1, 4, 8, 8]) == decode(VALID16)
    with pytest.raises(MessageError, match=r"feature shape \(1, 4, 8, 8\) does not match the expected \(1, 4, 8, 16\)"):
        decode(VALID16, expect_shape=(1, 4, 8, 16))
    with pytest.raises(MessageError, match="feature dtype float16 does not match the expected float32"):
        decode(VALID16, expect_dtype="float32")
    with pytest.raises(MessageError, match="feature dtype float32 does not match the expected float16"):
        decode(VALID32, expect_dtype="float16")


def test_bad_arguments_are_programming_errors():
    with pytest.raises(ValueError, match="expect_dtype"):
        decode(VALID16, expect_dtype="float64")
    with pytest.raises(ValueError, match="max_payload"):
        decode(VALID16, max_payload=-1)
    with pytest.raises(TypeError, match="max_payload"):
        decode(VALID16, max_payload=1.5)


@pytest.mark.parametrize("data", [None, 17, "a string", [1, 2, 3], memoryview(np.zeros(64, np.uint8))[::2]], ids=repr)
def test_non_bytes_input(data):
    with pytest.raises(MessageError, match="bytes-like"):
        decode(data)


def test_released_memoryview():
    view = memoryview(VALID16)
    view.release()
    with pytest.raises(MessageError, match="unusable"):
        decode(view)


def test_other_bytes_like_inputs():
    words = np.frombuffer(VALID16, np.uint32)  # a non-byte memoryview format
    assert decode(memoryview(words)) == decode(VALID16)
    assert decode(bytearray(VALID32)) == decode(VALID32)


# --------------------------------------------------------------------------- property tests


def decodes_or_refuses(data) -> None:
    """decode() either returns a valid Message or raises MessageError, nothing else."""
    try:
        msg = decode(data)
    except MessageError:
        return
    assert_valid(msg)


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=4096))
def test_random_bytes_only_raise_message_error(data):
    decodes_or_refuses(data)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=512), st.binary(max_size=600))
def test_random_length_prefixed_header_only_raises_message_error(header, payload):
    decodes_or_refuses(assemble(b"{" + header + b"}", payload))


# the fuzzers below also run over the other codecs (int8, sparse, sparse int8; tests/test_codecs.py has their own)
VALID_CODECS = [
    encode(make_message("float32", seed=2), "int8"),
    encode(make_message("float16", seed=3), "sparse-fp16", cells=[0, 9, 17, 40, 63]),
    encode(make_message("float32", seed=4), "sparse-int8", cells=[2, 3, 50]),
]
BASES = st.sampled_from([VALID16, VALID32, *VALID_CODECS])
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5),
    max_leaves=20,
)
HEADER_PATHS = (
    [[META], [BEV]] + [[META, k] for k in split(VALID16)[0][META]] + [[BEV, k] for k in split(VALID16)[0][BEV]]
)


@settings(max_examples=1000, deadline=None)
@given(BASES, st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=1, max_size=8))
def test_flipped_bytes_only_raise_message_error(base, flips):
    data = bytearray(base)
    for position, xor in flips:
        data[position % len(data)] ^= xor
    decodes_or_refuses(bytes(data))


@settings(max_examples=1000, deadline=None)
@given(BASES, st.integers(0, 10**6))
def test_truncated_messages_only_raise_message_error(base, cut):
    data = base[: cut % len(base)]
    with pytest.raises(MessageError):
        decode(data)


@settings(max_examples=1000, deadline=None)
@given(BASES, st.integers(0, 10**6), st.binary(min_size=1, max_size=16))
def test_inserted_bytes_only_raise_message_error(base, position, extra):
    position %= len(base) + 1
    decodes_or_refuses(base[:position] + extra + base[position:])


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(BASES, JSON, st.booleans())
def test_random_json_header_only_raises_message_error(base, header, keep_length):
    _, payload = split(base)
    raw = json.dumps(header).encode()
    if keep_length:  # also as a correctly framed header of the original length, when it fits
        n = int.from_bytes(base[:8], "little")
        raw = raw.ljust(n) if len(raw) <= n else raw
    with pytest.raises(MessageError):  # no random JSON has the exact keys and metadata strings
        decode(assemble(raw, payload))


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(BASES, st.sampled_from(HEADER_PATHS), JSON | st.text(max_size=30), st.booleans())
def test_random_header_fields_only_raise_message_error(base, path, value, delete):
    data = mutate_header(base, _delete(path) if delete else _set(path, value))
    decodes_or_refuses(data)


finite = st.floats(allow_nan=False, allow_infinity=False)
name = st.text(min_size=1, max_size=40).filter(str.isprintable)  # ids are printable: they are shown in texts and logs


@st.composite
def messages(draw):
    dtype = draw(st.sampled_from(["float16", "float32"]))
    shape = (1, *draw(st.tuples(st.integers(1, 4), st.integers(1, 6), st.integers(1, 6))))
    seed = draw(st.integers(0, 2**32 - 1))
    feature = (np.random.default_rng(seed).standard_normal(shape) * 100).astype(dtype)
    return Message(
        protocol_id=draw(name),
        protocol_version=draw(name),
        group=draw(name),
        sender=draw(name),
        timestamp=draw(finite),
        pose=tuple(draw(st.lists(finite, min_size=6, max_size=6))),
        feature=feature,
    )


@settings(max_examples=300, deadline=None)
@given(messages())
def test_random_valid_messages_round_trip_and_load_in_safetensors(msg):
    data = encode(msg)
    out = decode(data, expect_shape=msg.feature.shape, expect_dtype=msg.feature.dtype.name)
    assert out == msg
    assert_valid(out)
    np.testing.assert_array_equal(safetensors.numpy.load(data)["protocol_bev"], msg.feature)
