"""Hostile traffic through the vehicle's one receive call (:meth:`Engine.receive`), as a group member or a hostile
pack publisher would send it: real packs, real credentials, real onnxruntime sessions.

Each class of traffic is held to what :mod:`stamp_deploy.runtime.reception` promises: a bad message is refused with
its reason and never raises, the frame's good messages give the features they give alone, a refused message never
enters the replay cache, and the work of a frame is bounded by what the engine holds, not by what arrives.
"""

from __future__ import annotations

import json
import shutil
import tracemalloc
import warnings

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from hypothesis import given, settings
from hypothesis import strategies as st

from stamp_deploy.atomic import sha256_bytes
from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.export.frame import random_pack
from stamp_deploy.pack.manifest import PackError
from stamp_deploy.runtime.engine import Engine, EngineError, Limits
from stamp_deploy.runtime.guard import open_profile
from stamp_deploy.runtime.message import MAX_PAYLOAD_BYTES, Message, encode
from stamp_deploy.runtime.reception import REASONS
from stamp_deploy.runtime.trust import Identity, TrustError, issue_credential
from stamp_deploy.spec import FeatureSpec

NOW = 1_800_000_000.0  # the receivers' clock in these tests
DAY = 86400.0
AGENT = "agent5-camera-lss-small-det"  # the smallest zoo agent: its fusion and decoder take what the packs revert
LOCAL, PROTO = FeatureSpec.square(16, 32, 32.0), FeatureSpec.square(4, 16, 32.0)  # LOCAL: AGENT's feature
PROTOCOL = ("random", "0")  # what random_pack's manifests say
EGO = [0.0] * 6
POSE = (4.0, -2.0, 0.0, 0.0, 30.0, 0.0)
# g1's pack has a guard that passes any plausible feature (its tests still run), g2's pack has none
LENIENT = open_profile(PROTO.channels)
MEMBERS = {
    "cav-1": "g1",
    "cav-2": "g1",
    "cav-3": "g2",
    "cav-4": "g2",  # the good senders
    "cav-h1": "g1",
    "cav-h2": "g2",
    "cav-h3": "g1",
    "cav-h4": "g2",
}  # members that send hostile traffic


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _public_pem(key, path):
    path.write_bytes(
        key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Two groups' real packs (g1 guarded, g2 without a guard profile), their authorities, members' identities."""
    base = tmp_path_factory.mktemp("hostile")
    packs = {}
    with torch.random.fork_rng():
        torch.manual_seed(0)  # the same random weights every run
        for g, guard in (("g1", LENIENT), ("g2", None)):
            pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
            packs[g] = random_pack(base / g, pair, f"{g}--random", g, golden=1, guard=guard)
    authorities = {g: _key() for g in ("g1", "g2", "rogue")}
    keys = {m: _key() for m in MEMBERS}

    def identity(member, group=None, authority=None, name=None) -> Identity:
        group = group or MEMBERS[member]
        cred = issue_credential(
            authorities[authority or group],
            keys[member].public_key(),
            name or member,
            group,
            *PROTOCOL,
            NOW - DAY,
            NOW + DAY,
            model="random",
        )
        return Identity(keys[member], cred)

    return {
        "packs": packs,
        "identities": {m: identity(m) for m in MEMBERS},
        "identity": identity,
        "authority_pubs": {g: _public_pem(authorities[g], base / f"{g}.pub") for g in ("g1", "g2")},
    }


def _receiver(world, limits: Limits | None = None) -> Engine:
    engine = Engine(threads=1, clock=lambda: NOW, limits=limits)
    for g in ("g1", "g2"):
        engine.load(world["packs"][g])
        engine.trust_group(g, world["authority_pubs"][g])
    return engine


def _feature(seed: int, shape=PROTO.shape, dtype=np.float16) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((1, *shape)).astype(dtype)


def _wire(sender: str, ts: float, pose=POSE, feature=None, seed: int = 0, group=None, codec=None) -> bytes:
    feature = _feature(seed) if feature is None else feature
    return encode(Message(*PROTOCOL, group or MEMBERS[sender], sender, ts, tuple(pose), feature), codec)


def _signed(world, sender: str, ts: float, **kw) -> bytes:
    return world["identities"][sender].sign(_wire(sender, ts, **kw))


def _flipped(data: bytes, at: int = -64 - 100) -> bytes:
    """``data`` with one bit changed (by default a bit of the payload, which the signature covers)."""
    out = bytearray(data)
    out[at] ^= 0x01
    return bytes(out)


def _rewritten(wire: bytes, edit, payload: bytes | None = None) -> bytes:
    """A version-1 message with its JSON header changed by ``edit(header)`` (and its payload by ``payload``): what
    a sender that does not use our encoder can put on the air."""
    n = int.from_bytes(wire[:8], "little")
    header = json.loads(wire[8 : 8 + n])
    edit(header)
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-(8 + len(text)) % 8)
    return len(text).to_bytes(8, "little") + text + (wire[8 + n :] if payload is None else payload)


def _verdicts(reception) -> list[tuple[int, bool, str]]:
    return [(v.index, v.accepted, v.reason) for v in reception.verdicts]


# --------------------------------------------------------------------------- class 1: one message wipes out a frame


def test_a_finite_but_huge_pose_is_refused_and_the_frame_keeps_its_good_messages(world):
    good = [
        _signed(world, "cav-1", NOW - 0.01, seed=1),
        _signed(world, "cav-3", NOW - 0.02, seed=3),
        _signed(world, "cav-2", NOW - 0.03, seed=2),
    ]
    hostile = [  # each from a member of a group this vehicle is in, signed: only its pose is wrong
        (_signed(world, "cav-h1", NOW - 0.01, pose=(1e40, 0.0, 0.0, 0.0, 0.0, 0.0)), "a coordinate beyond 1e+07 m"),
        (_signed(world, "cav-h2", NOW - 0.01, pose=(1e7, 0.0, 0.0, 0.0, 0.0, 0.0)), "1e+07 m from the ego, beyond"),
        (_signed(world, "cav-h3", NOW - 0.01, pose=(1.0, 2.0, 0.0, 0.0, 1e30, 0.0)), "an angle beyond 360 degrees"),
        (_signed(world, "cav-h4", NOW - 0.01, pose=(1.0, 2.0, -3e38, 0.0, 0.0, 0.0)), "a coordinate beyond 1e+07 m"),
        (_signed(world, "cav-h1", NOW - 0.02, pose=(0.0, -1e41, 0.0, 0.0, 0.0, 0.0)), "a coordinate beyond 1e+07 m"),
    ]  # (the last: a warp of it would overflow float32)
    alone = _receiver(world).receive(good, EGO)
    assert alone.accepted == [0, 1, 2]
    frame = [hostile[0][0], good[0], hostile[1][0], good[1], hostile[2][0], good[2], hostile[3][0], hostile[4][0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not even an overflow warning: the pose is judged before any arithmetic
        r = _receiver(world).receive(frame, EGO)
    assert r.accepted == [1, 3, 5] and np.array_equal(r.features, alone.features)
    assert _verdicts(r) == [
        (0, False, "out-of-range"),
        (1, True, "accepted"),
        (2, False, "out-of-range"),
        (3, True, "accepted"),
        (4, False, "out-of-range"),
        (5, True, "accepted"),
        (6, False, "out-of-range"),
        (7, False, "out-of-range"),
    ]
    for v, (_, words) in zip([r.verdicts[i] for i in (0, 2, 4, 6, 7)], hostile):
        assert words in v.text and v.sender.startswith("cav-h"), v.text


def test_a_message_refused_in_a_frame_is_no_replay_in_the_next_one(world):
    """Only accepted messages enter the replay cache: one refused over capacity comes through when sent again,
    while a retry of one the engine accepted is a replay."""
    good = [_signed(world, m, NOW - 0.01 * (k + 1), seed=k) for k, m in enumerate(("cav-1", "cav-3", "cav-2"))]
    huge = _signed(world, "cav-h1", NOW - 0.01, pose=(0.0, -1e41, 0.0, 0.0, 0.0, 0.0))
    engine = _receiver(world, Limits(max_senders=2))
    first = engine.receive([huge, *good], EGO)
    assert _verdicts(first) == [
        (0, False, "out-of-range"),
        (1, True, "accepted"),
        (2, True, "accepted"),
        (3, False, "over-capacity"),
    ]
    again = engine.receive([good[2], huge, good[0]], EGO)
    assert _verdicts(again) == [(0, True, "accepted"), (1, False, "out-of-range"), (2, False, "replayed")]
    assert np.array_equal(again.features, _receiver(world).receive([good[2]], EGO).features)
    assert np.array_equal(first.features, _receiver(world).receive(good[:2], EGO).features)


# --------------------------------------------------------------------------- class 2: no bound per sender or frame


def test_a_member_flooding_a_frame_gets_one_message_reverted(world):
    n = 1000
    stamps = [NOW - 0.2 + 0.0002 * i for i in range(n)]  # distinct, all fresh; the newest last
    flood = [_signed(world, "cav-1", ts, seed=i % 7) for i, ts in enumerate(stamps)]
    good = _signed(world, "cav-3", NOW - 0.01, seed=3)
    # every message looked at (Limits.max_messages above the flood): the newest is kept, the rest superseded unverified
    looked = flood[:-1] + [good, flood[-1]]
    looked[10] = _flipped(looked[10])  # an older forgery: superseded, its signature never checked
    r = _receiver(world, Limits(max_messages=2 * n)).receive(looked, EGO)
    assert r.accepted == [n - 1, n] and r.features.shape == (2, *LOCAL.shape)  # two messages reverted, not 1001
    reasons = [v.reason for v in r.verdicts]
    assert reasons[: n - 1] == ["superseded"] * (n - 1) and reasons[n - 1 :] == ["accepted", "accepted"]
    alone = _receiver(world).receive([good, flood[-1]], EGO)
    assert np.array_equal(r.features, alone.features)
    # the newest forged: the newest that verifies is kept
    forged = flood[:-1] + [_flipped(flood[-1])]
    r = _receiver(world, Limits(max_messages=2 * n)).receive(forged, EGO)
    assert r.accepted == [n - 2] and r.verdicts[n - 1].reason == "bad-signature"
    assert {v.reason for v in r.verdicts[: n - 2]} == {"superseded"}
    # the engine's default bound: max_messages looked at, in turn from each credential, the rest refused unread
    limits = Limits()
    newest_first = flood[::-1]
    newest_first[-1] = _flipped(newest_first[-1])
    r = _receiver(world, limits).receive([*newest_first, good], EGO)  # the flood first cannot crowd the good one out
    m = limits.max_messages
    assert r.accepted == [0, n] and r.features.shape[0] == 2
    assert [v.reason for v in r.verdicts[1 : m - 1]] == ["superseded"] * (m - 2)
    assert all(
        v.reason == "over-capacity" and "Limits.max_messages" in v.text and v.sender is None
        for v in r.verdicts[m - 1 : n]
    )
    assert len(r.verdicts) == n + 1


def test_more_senders_than_the_limit_are_refused_over_capacity(world):
    members = ["cav-1", "cav-3", "cav-2", "cav-4", "cav-h1", "cav-h2"]
    frame = [_signed(world, m, NOW - 0.01, seed=k) for k, m in enumerate(members)]
    r = _receiver(world, Limits(max_senders=3)).receive(frame, EGO)
    assert r.accepted == [0, 1, 2] and r.features.shape[0] == 3
    assert all(v.reason == "over-capacity" and "Limits.max_senders" in v.text for v in r.verdicts[3:])
    assert np.array_equal(r.features, _receiver(world).receive(frame[:3], EGO).features)


# --------------------------------------------------------------------------- class 3: work before checks


def _huge_grid(world, sender="cav-1", ts=NOW - 0.01) -> tuple[bytes, int]:
    """A tiny sparse message of one cell declaring a 4 x 2048 x 2048 float32 grid (64 MiB decoded: the most a
    reader's payload bound admits), signed by a member: the bytes and the decoded size."""
    grid = [1, PROTO.channels, 2048, 2048]
    wire = encode(
        Message(*PROTOCOL, MEMBERS[sender], sender, ts, POSE, _feature(0, dtype=np.float32)), "sparse-fp32", cells=[0]
    )
    values = PROTO.channels * 4  # bytes of the one cell's values, then its index

    def edit(header):
        header["__metadata__"]["grid"] = json.dumps(grid, separators=(",", ":"))
        header["cell_index"] = {"dtype": "U32", "shape": [1], "data_offsets": [values, values + 4]}  # > 65536 cells

    n = int.from_bytes(wire[:8], "little")
    payload = wire[8 + n : 8 + n + values] + (0).to_bytes(4, "little")
    return world["identities"][sender].sign(_rewritten(wire, edit, payload)), int(np.prod(grid)) * 4


def _peak_bytes(call) -> tuple[object, int]:
    """``call()`` and the peak of the memory it allocated (Python and numpy, as tracemalloc sees them)."""
    tracemalloc.start()
    try:
        out = call()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak


def test_a_tiny_message_declaring_a_huge_grid_is_refused_before_it_is_decoded(world):
    tiny, decoded = _huge_grid(world)
    assert len(tiny) < 1024 and decoded == MAX_PAYLOAD_BYTES
    engine = _receiver(world)
    good = _signed(world, "cav-3", NOW - 0.02, seed=3)
    engine.receive([_signed(world, "cav-2", NOW - 0.05)], EGO)  # warm: sessions run once, the credential cache
    r, peak = _peak_bytes(lambda: engine.receive([tiny, good], EGO))
    assert _verdicts(r) == [(0, False, "wrong-shape"), (1, True, "accepted")]
    assert "[1, 4, 2048, 2048]" in r.verdicts[0].text and r.verdicts[0].sender == "cav-1"
    assert peak < decoded / 64, f"receiving a {len(tiny)}-byte message allocated {peak} bytes at its peak"
    # a forged one the same: its shape is judged before its signature
    assert _receiver(world).receive([_flipped(tiny, -64 - 1)], EGO).verdicts[0].reason == "wrong-shape"


def test_an_envelope_too_large_to_be_valid_is_refused_before_it_is_hashed_or_copied(world):
    big = _signed(world, "cav-1", NOW - 0.01, feature=_feature(1, (PROTO.channels, 256, 256), np.float32))
    engine = _receiver(world)
    assert engine.receive([big], EGO).verdicts[0].reason == "too-large"  # a valid signature: still too large
    assert engine.receive([_flipped(big)], EGO).verdicts[0].reason == "too-large"  # a forged one: not even hashed
    huge = bytearray(64 * 1024 * 1024)  # a radio buffer: mutable, so any copy of it would show
    head = big[:-64]
    huge[: len(head)] = head
    good = _signed(world, "cav-3", NOW - 0.02, seed=3)
    engine.receive([_signed(world, "cav-2", NOW - 0.05)], EGO)  # warm
    r, peak = _peak_bytes(lambda: engine.receive([huge, good, memoryview(huge)], EGO))
    assert _verdicts(r) == [(0, False, "too-large"), (1, True, "accepted"), (2, False, "too-large")]
    assert f"{len(huge)} bytes" in r.verdicts[0].text
    assert peak < len(huge) / 64, f"refusing a {len(huge)}-byte message allocated {peak} bytes at its peak"


# --------------------------------------------------------------------------- class 4: nothing checks what comes out


@pytest.fixture(scope="module")
def agent_pack(tmp_path_factory):
    """The zoo's AGENT exported as an agent pack (fusion layer + decoder), one real scene as its golden samples."""
    from stamp_deploy.export.agent_pack import export_agent_pack

    out = tmp_path_factory.mktemp("agent")
    export_agent_pack(AGENT, out / AGENT, root=out / "data")
    return out / AGENT


def test_a_payload_that_reverts_to_non_finite_features_is_refused_and_the_scene_still_fuses(world, agent_pack):
    channels = np.arange(PROTO.channels)[None, :, None, None]
    bombs = {  # finite float32, as the fp32 codec carries them
        "cav-4": np.broadcast_to(np.where(channels % 2 == 0, -3e38, 3e38), (1, *PROTO.shape)).astype(np.float32),
        "cav-h2": np.full((1, *PROTO.shape), np.finfo(np.float32).max, np.float32),
    }
    engine = _receiver(world)
    g2 = engine.for_group("g2").name  # a pack without a guard: nothing judges the payload before it is reverted
    reverted = [engine.run(g2, "reverter", b) for b in bombs.values()]
    assert not all(np.isfinite(x).all() for x in reverted)  # what the attack does: the reverter overflows
    good = [_signed(world, "cav-1", NOW - 0.01, seed=1), _signed(world, "cav-3", NOW - 0.02, seed=3)]
    bad = [_signed(world, m, NOW - 0.01, feature=b, codec="fp32") for m, b in bombs.items()]
    engine.load_agent(agent_pack)
    r = engine.receive([good[0], bad[0], good[1], bad[1]], EGO)
    assert _verdicts(r) == [
        (0, True, "accepted"),
        (1, False, "bad-feature"),
        (2, True, "accepted"),
        (3, False, "bad-feature"),
    ]
    assert all("not finite or beyond" in r.verdicts[i].text for i in (1, 3))
    assert np.isfinite(r.features).all()
    assert np.array_equal(r.features, _receiver(world).receive(good, EGO).features)
    # the pack without a guard says so in its verdicts; the guarded pack's verdicts do not
    assert all("without a guard profile" in r.verdicts[i].text and r.verdicts[i].guard is None for i in (1, 2, 3))
    assert "guard" not in r.verdicts[0].text and r.verdicts[0].guard is not None
    ego = np.random.default_rng(9).standard_normal((1, *LOCAL.shape), dtype=np.float32)
    out = engine.fuse_decode(np.concatenate([ego, r.features]))
    assert out and all(np.isfinite(v).all() for v in out.values())


# --------------------------------------------------------------------------- class 5: edges that answer wrongly


def _copy_pack(world, tmp_path, name: str):
    """A copy of g1's pack and its manifest (a dict) to change; ``write()`` puts the manifest back."""
    pack = tmp_path / name
    shutil.copytree(world["packs"]["g1"], pack)
    manifest = json.loads((pack / "manifest.json").read_text())
    return pack, manifest, lambda: (pack / "manifest.json").write_text(json.dumps(manifest, indent=2))


def test_a_guard_profile_of_the_wrong_channel_count_refuses_the_pack_at_load(world, tmp_path):
    pack, manifest, write = _copy_pack(world, tmp_path, "bad-guard")
    manifest["guard"] = open_profile(3).to_dict()  # a well-formed profile, of 3 channels
    write()
    engine = Engine(threads=1, clock=lambda: NOW)
    with pytest.raises(PackError) as info:
        engine.load(pack)
    text = str(info.value)
    assert f"{pack}: manifest guard" in text and "basis of 3 channels" in text and "protocol feature has 4" in text
    assert engine.packs == {}


@pytest.mark.parametrize("sender", ["cav\x1b[31m", "cav\u202e1-vac", "cav\x00", "cav\n1", "cav\u200b"])
def test_a_sender_id_with_unprintable_characters_is_refused_and_never_printed_raw(world, sender):
    def claim(header):
        header["__metadata__"]["sender"] = sender

    identity = world["identities"]["cav-1"]
    claimed = identity.sign(_rewritten(_wire("cav-1", NOW - 0.01), claim))  # a member claiming such an id
    raw = sender.encode("utf-8")  # a credential naming such an id, as a hostile authority would write it:
    placeholder = world["identity"]("cav-h1", name="#" * len(raw))  # its bytes where a printable id of that length was
    own = placeholder.sign(_rewritten(_wire("cav-h1", NOW - 0.01), claim)).replace(b"#" * len(raw), raw, 1)
    good = _signed(world, "cav-3", NOW - 0.02, seed=3)
    r = _receiver(world).receive([claimed, good, own], EGO)
    assert _verdicts(r) == [(0, False, "malformed"), (1, True, "accepted"), (2, False, "bad-credential")]
    assert "not printable" in r.verdicts[0].text and r.verdicts[0].sender == "cav-1"
    assert "not printable" in r.verdicts[2].text and r.verdicts[2].sender is None  # no such id is ever reported
    for v in r.verdicts:
        assert v.text.isprintable(), v.text
    with pytest.raises(TrustError, match="not printable"):  # and no authority of ours issues one
        issue_credential(_key(), _key().public_key(), sender, "g1", *PROTOCOL, NOW - DAY, NOW + DAY, model="random")


def _failing_adapter(manifest: dict) -> bytes:
    """A valid ONNX adapter with the pack's input and output that onnxruntime fails to run once the input's largest
    value reaches 1: it adds the entry of a one-entry table indexed by that value (a Gather out of bounds)."""
    import onnx
    from onnx import TensorProto, helper

    entry = manifest["models"]["adapter"]
    (inp,), out = entry["inputs"], entry["output"]
    c_out = out["shape"][1]

    def dims(shape):
        return ["batch", *shape[1:]]

    nodes = [
        helper.make_node("Slice", ["x", "starts", "ends", "axes"], ["sliced"]),
        helper.make_node("AveragePool", ["sliced"], ["pooled"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("ReduceMax", ["x"], ["top"], keepdims=0),
        helper.make_node("Cast", ["top"], ["index"], to=TensorProto.INT64),
        helper.make_node("Gather", ["table", "index"], ["bias"]),
        helper.make_node("Add", ["pooled", "bias"], [out["name"]]),
    ]
    nodes[0].input[0] = nodes[2].input[0] = inp["name"]
    inits = [
        helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
        helper.make_tensor("ends", TensorProto.INT64, [1], [c_out]),
        helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
        helper.make_tensor("table", TensorProto.FLOAT, [1], [0.0]),
    ]
    io = [helper.make_tensor_value_info(t["name"], TensorProto.FLOAT, dims(t["shape"])) for t in (inp, out)]
    graph = helper.make_graph(nodes, "adapter", io[:1], io[1:], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", entry["opset"])])
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


def test_an_onnxruntime_failure_at_run_time_is_an_engine_error(world, tmp_path):
    pack, manifest, write = _copy_pack(world, tmp_path, "failing")
    blob = _failing_adapter(manifest)
    (pack / "adapter.onnx").write_bytes(blob)
    manifest["files"]["adapter.onnx"] = manifest["models"]["adapter"]["sha256"] = sha256_bytes(blob)
    manifest["models"]["adapter"]["size_bytes"] = len(blob)
    write()
    engine = Engine(threads=1, clock=lambda: NOW)
    name = engine.load(pack).name  # a pack as its publisher made it: intact, its graph valid
    ok = np.zeros((1, *LOCAL.shape), np.float32)
    assert engine.run(name, "adapter", ok).shape == (1, *PROTO.shape)
    bad = np.full((1, *LOCAL.shape), 5.0, np.float32)
    with pytest.raises(EngineError, match=r"adapter: onnxruntime failed on inputs of shape \[1, 16, 32, 32\]"):
        engine.run(name, "adapter", bad)
    with pytest.raises(EngineError, match="onnxruntime failed"):
        engine.broadcast("g1", bad, sender="cav-1", pose=POSE)


# --------------------------------------------------------------------------- the property: any mix of the above

GOOD = ("cav-1", "cav-2", "cav-3", "cav-4")  # distinct members of g1 and g2
HOSTILE_KINDS = ("huge-pose", "bit-flip", "non-member", "oversized", "wrong-shape", "older")
HOSTILE_REASONS = {
    "huge-pose": "out-of-range",
    "bit-flip": "bad-signature",
    "non-member": "non-member",
    "oversized": "too-large",
    "wrong-shape": "wrong-shape",
    "older": "superseded",
}
HUGE_POSES = (
    (1e40, 0.0, 0.0, 0.0, 0.0, 0.0),
    (0.0, -1e41, 0.0, 0.0, 0.0, 0.0),
    (1e7, 0.0, 0.0, 0.0, 0.0, 0.0),
    (1.0, 2.0, 0.0, 0.0, 1e30, 0.0),
)
T1, T2 = NOW - 0.1, NOW - 0.02  # the good messages' timestamps in the first frame and in the retry


@st.composite
def hostile_frames(draw):
    """(good senders, hostile messages as (kind, sender, step), the order of the whole frame)."""
    good = draw(st.lists(st.sampled_from(GOOD), min_size=1, max_size=len(GOOD), unique=True))
    senders = (*GOOD, "cav-h1", "cav-h2")  # a hostile message may claim to be from a good sender, in the frame or not
    hostile = draw(
        st.lists(
            st.tuples(st.sampled_from(HOSTILE_KINDS), st.integers(0, len(senders) - 1), st.integers(1, 5)), max_size=20
        )
    )
    hostile = [
        (k, good[i % len(good)] if k == "older" else senders[i], step)  # an older one: of a good sender's
        for k, i, step in hostile
    ]
    order = draw(st.permutations(range(len(good) + len(hostile))))
    return good, hostile, order


def _hostile(world, kind: str, sender: str, step: int) -> bytes:
    newer = T1 + 0.001 * step  # newer than the good messages: it must not displace them
    if kind == "huge-pose":
        return _signed(world, sender, newer, pose=HUGE_POSES[step % 4], seed=step)
    if kind == "bit-flip":
        return _flipped(_signed(world, sender, newer, seed=step), -64 - 1 - 37 * step)
    if kind == "non-member":
        return world["identity"](sender, authority="rogue").sign(_wire(sender, newer, seed=step))
    if kind == "oversized":
        return _signed(world, sender, newer, feature=_feature(step, (PROTO.channels, 128, 128), np.float32))
    if kind == "wrong-shape":
        return _signed(world, sender, newer, feature=_feature(step, (PROTO.channels, 8, 8)))
    return _signed(world, sender, T1 - 0.001 * step, seed=step + 10)  # older


def _good(world, sender: str, ts: float) -> bytes:
    """Sender's good message at ``ts``: its feature and pose the same at any time."""
    k = GOOD.index(sender)
    return _signed(world, sender, ts, seed=k, pose=(3.0 * k, 1.0, 0.0, 0.0, 20.0, 0.0))


@settings(max_examples=25, deadline=None)
@given(hostile_frames())
def test_any_mix_of_hostile_messages_leaves_the_good_ones_as_they_are_alone(world, drawn):
    good_senders, hostile, order = drawn
    good = [_good(world, s, T1) for s in good_senders]
    bad = [_hostile(world, *h) for h in hostile]
    everything = good + bad
    frame = [everything[i] for i in order]
    where = {i: k for k, i in enumerate(order)}  # message i of `everything` is message where[i] of the frame
    good_at = sorted(where[i] for i in range(len(good)))
    alone = _receiver(world).receive([frame[k] for k in good_at], EGO)  # in the frame's relative order
    assert alone.accepted == list(range(len(good)))
    engine = _receiver(world)
    r = engine.receive(frame, EGO)
    assert r.accepted == good_at and np.array_equal(r.features, alone.features)
    for j, (kind, sender, _) in enumerate(hostile):
        v = r.verdicts[where[len(good) + j]]
        assert not v.accepted and v.reason == HOSTILE_REASONS[kind], (kind, sender, v)
    assert all(r.verdicts[k].reason == "accepted" for k in good_at)
    # the next frame: fresh copies of the good messages, with the same hostile ones again
    retry = [_good(world, s, T2) for s in good_senders] + bad
    again = engine.receive([retry[i] for i in order], EGO)
    assert again.accepted == good_at and np.array_equal(again.features, alone.features)
    assert all(v.reason in REASONS and v.reason != "replayed" for v in again.refused)
