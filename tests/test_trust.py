"""Authenticated wire messages: credentials, signed envelopes and revocation lists, through the trust layer and
through the engine on real packs; each refusal with its reason, and no mutation of a signed message accepted."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from stamp_cli.main import app
from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.export.frame import random_pack
from stamp_deploy.pack.signing import generate_keys
from stamp_deploy.runtime.engine import Engine, EngineError, Verdict
from stamp_deploy.runtime.message import Message, decode, encode
from stamp_deploy.runtime.reception import REASONS as RECEPTION_REASONS
from stamp_deploy.runtime.trust import (
    REASONS,
    GroupTrust,
    Identity,
    Opened,
    Refusal,
    TrustError,
    credential_id,
    envelope_overhead,
    is_signed,
    issue_credential,
    read_credential,
    read_revocations,
    revoke,
    sign_revocations,
)
from stamp_deploy.runtime.trust.keys import _sign
from stamp_deploy.spec import FeatureSpec

NOW = 1_800_000_000.0  # the receivers' clock in these tests
DAY = 86400.0
LOCAL, PROTO = FeatureSpec.square(8, 16, 32.0), FeatureSpec.square(4, 16, 32.0)
PROTOCOL = ("random", "0")  # what random_pack's manifests say
EGO = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Real packs of two groups, their authorities' key files, members' keys and credentials."""
    base = tmp_path_factory.mktemp("trust")
    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    packs = {g: random_pack(base / g, pair, f"{g}--random", g) for g in ("g1", "g2")}
    keys = {}
    for name in ("g1-authority", "g2-authority", "rogue-authority", "cav-1", "cav-2"):
        priv, pub = generate_keys(base / "keys", name)
        keys[name] = (priv, pub)
    creds = {}
    for member, group in (("cav-1", "g1"), ("cav-2", "g2")):
        creds[member] = base / f"{member}.cred"
        creds[member].write_bytes(
            issue_credential(
                keys[f"{group}-authority"][0],
                keys[member][1],
                member,
                group,
                *PROTOCOL,
                NOW - DAY,
                NOW + DAY,
                model="random",
            )
        )
    return {"base": base, "packs": packs, "keys": keys, "creds": creds}


def _receiver(world, **kw) -> Engine:
    engine = Engine(threads=1, clock=lambda: NOW, **kw)
    for g in ("g1", "g2"):
        engine.load(world["packs"][g])
        engine.trust_group(g, world["keys"][f"{g}-authority"][1])
    return engine


def _feature(seed=0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((1, *PROTO.shape)).astype(np.float16)


def _wire(group="g1", sender="cav-1", timestamp=NOW, protocol=PROTOCOL, seed=0) -> bytes:
    return encode(Message(*protocol, group, sender, timestamp, (1.0, 2.0, 0.0, 0.0, 30.0, 0.0), _feature(seed)))


def _identity(
    world, member="cav-1", group="g1", authority=None, protocol=PROTOCOL, not_before=NOW - DAY, not_after=NOW + DAY
) -> Identity:
    """An identity of ``member``'s real key with a credential issued as asked (by default: its group's authority)."""
    key = world["keys"][member]
    cred = issue_credential(
        authority or world["keys"][f"{group}-authority"][0],
        key[1],
        member,
        group,
        *protocol,
        not_before,
        not_after,
        model="random",
    )
    return Identity(key[0], cred)


def _refusal(engine: Engine, data: bytes, now: float | None = NOW) -> Verdict:
    """The engine's verdict on a frame of the one message ``data``, which it must refuse (never raise)."""
    frame = engine.receive([data], EGO, now=now)
    (v,) = frame.verdicts
    assert not v.accepted and frame.accepted == [] and v.reason in RECEPTION_REASONS
    return v


def _accepted(engine: Engine, data: bytes, ego=EGO, now: float | None = None) -> np.ndarray:
    """The local feature of the one message ``data``, which the engine must accept."""
    frame = engine.receive([data], ego, now=now)
    assert frame.accepted == [0], frame.verdicts
    return frame.features


# --------------------------------------------------------------------------- formats


def test_a_credential_is_compact_strict_and_named_by_its_signed_content():
    authority, member = _key(), _key()
    cred = issue_credential(
        authority,
        member.public_key(),
        "cav-7",
        "protocol",
        "stamp-sim",
        "1.0",
        NOW,
        NOW + DAY,
        model="agent1-lidar-voxel-attn-det",
    )
    c = read_credential(cred)
    assert (c.member, c.group, c.protocol_id, c.protocol_version, c.model) == (
        "cav-7",
        "protocol",
        "stamp-sim",
        "1.0",
        "agent1-lidar-voxel-attn-det",
    )
    assert (
        len(cred) == 131 + len("cav-7protocolstamp-sim1.0" + "agent1-lidar-voxel-attn-det") and cred[:5] == b"STCR\x02"
    )
    assert (c.not_before_ms, c.not_after_ms) == (int(NOW * 1000), int((NOW + DAY) * 1000))
    assert c.public_key == member.public_key().public_bytes(
        serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint
    )
    der = authority.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    h = hashes.Hash(hashes.SHA256())
    h.update(der)
    assert c.authority_key_id == h.finalize()[:8]
    h = hashes.Hash(hashes.SHA256())
    h.update(cred[:-64])
    assert credential_id(cred) == c.id == h.finalize().hex()
    bad = {
        "trailing": cred + b"\x00",
        "truncated": cred[:-1],
        "version": cred[:4] + b"\x03" + cred[5:],
        "version 1": cred[:4] + b"\x01" + cred[5:],  # names no model
        "magic": b"XTCR" + cred[4:],
        "empty string": cred[:5] + b"\x00" + cred[6:],
        "point": cred[:62] + b"\x04" + cred[63:],  # after the magic, version and 5 + 52 bytes of strings
        "utf-8": cred[:6] + b"\xff" + cred[7:],
    }
    for what, data in bad.items():
        with pytest.raises(Refusal) as info:
            read_credential(data)
        assert info.value.reason == "bad-credential", what
    with pytest.raises(TrustError, match="must be after not_before"):
        issue_credential(authority, member.public_key(), "cav-7", "g", "p", "1", NOW, NOW, model="random")
    with pytest.raises(TrustError, match="1 to 255 bytes"):
        issue_credential(authority, member.public_key(), "x" * 256, "g", "p", "1", NOW, NOW + 1, model="random")


def test_the_envelope_adds_under_300_bytes_and_is_told_apart_from_a_v1_message():
    authority, member = _key(), _key()
    cred = issue_credential(
        authority,
        member.public_key(),
        "cav-7",
        "protocol",
        "stamp-sim",
        "1.0",
        NOW,
        NOW + DAY,
        model="agent1-lidar-voxel-attn-det",
    )
    identity = Identity(member, cred)
    wire = encode(
        Message("stamp-sim", "1.0", "protocol", "cav-7", NOW, (0.0,) * 6, np.zeros((1, 64, 64, 64), np.float16))
    )
    signed = identity.sign(wire)
    assert len(signed) - len(wire) == identity.overhead == envelope_overhead(cred) == 254 < 300
    assert is_signed(signed) and not is_signed(wire)
    assert signed[:5] == b"STSG\x01" and int.from_bytes(signed[5:7], "little") == len(cred)
    assert signed[7 : 7 + len(cred)] == cred and signed[7 + len(cred) : -64] == wire
    s = int.from_bytes(signed[-32:], "big")
    assert s <= 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551 // 2  # low S
    with pytest.raises(TrustError, match="for another key"):
        Identity(_key(), cred)


# --------------------------------------------------------------------------- through the engine


def test_a_signed_message_is_accepted_and_equals_the_unsigned_path(world):
    sender = Engine(threads=1, clock=lambda: NOW)
    sender.load(world["packs"]["g1"])
    c = sender.identify("g1", world["keys"]["cav-1"][0], world["creds"]["cav-1"])
    assert (c.member, c.group) == ("cav-1", "g1")
    local = np.random.default_rng(1).standard_normal((1, *LOCAL.shape), dtype=np.float32)
    pose, ego = [6.0, -2.0, 0.0, 0.0, 35.0, 0.0], [1.0, 0.5, 0.0, 0.0, -10.0, 0.0]
    sent = sender.broadcast("g1", local, sender="cav-1", pose=pose)
    assert is_signed(sent.wire) and sent.trust_bytes == 71 + len(world["creds"]["cav-1"].read_bytes()) < 300
    assert sent.encoding.bytes == len(sent.wire)
    inner = sent.wire[7 + len(world["creds"]["cav-1"].read_bytes()) : -64]
    assert decode(inner).timestamp == NOW  # stamped by the engine's clock
    got = _accepted(_receiver(world), sent.wire, ego)
    lab = Engine(threads=1, accept_unsigned=True, freshness_s=None)
    lab.load(world["packs"]["g1"])
    assert np.array_equal(got, _accepted(lab, inner, ego))
    budget = sender.broadcast("g1", local, sender="cav-1", pose=pose, codec="sparse-int8", budget_bytes=1200)
    assert len(budget.wire) <= 1200 and budget.encoding.budget == 1200 and budget.encoding.cells < 16 * 16
    with pytest.raises(EngineError, match="credential for group 'g1' is 'cav-1'"):
        sender.broadcast("g1", local, sender="cav-9", pose=pose)
    with pytest.raises(EngineError, match="a credential for group 'g1', not 'g2'"):
        sender.identify("g2", world["keys"]["cav-1"][0], world["creds"]["cav-1"])


def test_every_refusal_through_the_engine_names_its_reason(world, tmp_path):
    engine = _receiver(world)
    good = _identity(world)
    cases = {
        "non-member": _identity(world, authority=world["keys"]["rogue-authority"][0]).sign(_wire()),
        "expired": _identity(world, not_before=NOW - 2 * DAY, not_after=NOW - DAY).sign(_wire()),
        "not-yet-valid": _identity(world, not_before=NOW + DAY, not_after=NOW + 2 * DAY).sign(_wire()),
        "wrong-group": _identity(world, "cav-2", "g2").sign(_wire(group="g1", sender="cav-2")),
        "wrong-protocol": _identity(world, protocol=("other", "0")).sign(_wire()),
        "sender-mismatch": good.sign(_wire(sender="cav-9")),
        "stale": good.sign(_wire(timestamp=NOW - 0.26)),
        "future": good.sign(_wire(timestamp=NOW + 0.06)),
        "unsigned": _wire(),
        "malformed": good.sign(b"\x00" * 40),
    }
    tampered = bytearray(good.sign(_wire(timestamp=NOW - 0.01)))
    tampered[-64 - 100] ^= 0x01  # one bit of the feature map
    cases["bad-signature"] = bytes(tampered)
    forged = bytearray(_identity(world).credential.raw)
    forged[-1] ^= 0x01  # the authority's signature
    cases["bad-credential"] = Identity(world["keys"]["cav-1"][0], bytes(forged)).sign(_wire())
    other = _identity(world, group="g9", authority=_key())  # a group no authority is trusted for
    text = {
        "non-member": "issued by authority",
        "expired": "expired at",
        "wrong-group": "claims group 'g1'",
        "sender-mismatch": "claims sender 'cav-9'",
        "stale": "s old",
        "bad-signature": "does not verify",
        "unsigned": "not signed",
        "wrong-protocol": "claims protocol 'random'",
    }
    for reason, data in cases.items():
        r = _refusal(engine, data)
        assert r.reason == reason, (reason, r.text)
        assert text.get(reason, "") in r.text
    assert _refusal(engine, other.sign(_wire(group="g9"))).reason == "non-member"
    # tolerated: within the window and the skew
    for ts in (NOW - 0.2, NOW - 0.249, NOW + 0.049):
        assert _accepted(engine, good.sign(_wire(timestamp=ts))).shape == (1, *LOCAL.shape)
    # replayed: the same message, or another one of the same group, sender and timestamp
    first = good.sign(_wire(timestamp=NOW - 0.1))
    _accepted(engine, first)
    assert _refusal(engine, first).reason == "replayed"
    assert _refusal(engine, good.sign(_wire(timestamp=NOW - 0.1, seed=5))).reason == "replayed"
    # revoked through a loaded revocation list: the credential the engine has cached too
    crl = tmp_path / "g1.crl"
    revoke(crl, world["keys"]["g1-authority"][0], good.credential.raw, NOW)
    assert engine.load_revocations(crl).sequence == 1
    assert _refusal(engine, good.sign(_wire(timestamp=NOW - 0.05))).reason == "revoked"
    # a group whose authority is trusted but whose pack this vehicle does not hold
    g3 = _key()
    pub = tmp_path / "g3.pub"
    pub.write_bytes(
        g3.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    engine.trust_group("g3", pub)
    r = _refusal(engine, _identity(world, group="g3", authority=g3).sign(_wire(group="g3")))
    assert r.reason == "no-pack" and "holds no pack for group 'g3'" in r.text


def test_unsigned_messages_are_read_only_when_the_engine_is_told_to(world):
    wire = _wire()
    assert _refusal(_receiver(world), wire).reason == "unsigned"
    lab = _receiver(world, accept_unsigned=True)
    assert _accepted(lab, wire).shape == (1, *LOCAL.shape)
    assert _refusal(lab, wire).reason == "replayed"  # still fresh and new, unless freshness_s=None
    replay = _receiver(world, accept_unsigned=True, freshness_s=None)
    for _ in range(2):
        assert _accepted(replay, wire, now=NOW + 1e6).shape == (1, *LOCAL.shape)


def test_receive_keeps_the_good_messages_and_reports_the_bad(world):
    good1, good2 = _identity(world), _identity(world, "cav-2", "g2")
    m0, m2 = good1.sign(_wire(timestamp=NOW - 0.02)), good2.sign(_wire("g2", "cav-2", NOW - 0.03, seed=2))
    bad = bytearray(good1.sign(_wire(timestamp=NOW - 0.04)))
    bad[-70] ^= 0xFF
    frame = [m0, bytes(bad), m2, good1.sign(_wire(timestamp=NOW - 1.0)), m0, b"junk"]
    engine = _receiver(world)
    ref = engine.receive([m0, m2], EGO).features
    r = _receiver(world).receive(frame, EGO)
    assert r.accepted == [0, 2] and r.features.shape == (2, *LOCAL.shape)
    assert np.array_equal(r.features, ref)
    assert [(v.index, v.accepted, v.reason) for v in r.verdicts] == [
        (0, True, "accepted"),
        (1, False, "superseded"),
        (2, True, "accepted"),
        (3, False, "stale"),
        (4, False, "replayed"),
        (5, False, "unsigned"),
    ]  # of cav-1's messages the newest is kept, unless it is bad
    assert (r.verdicts[1].sender, r.verdicts[1].group, r.verdicts[5].sender) == ("cav-1", "g1", None)
    assert [v.index for v in r.refused] == [1, 3, 4, 5]
    none = _receiver(world).receive([b"junk"], EGO)
    assert none.accepted == [] and none.features.shape == (0, *LOCAL.shape)
    with pytest.raises(EngineError, match="ego_pose"):
        engine.receive([m0], [0.0] * 5)


# --------------------------------------------------------------------------- the verifier alone


def test_revocation_lists_are_signed_sequenced_and_never_rolled_back(tmp_path):
    authority, rogue = _key(), _key()
    trust = GroupTrust()
    trust.trust("g", authority.public_key())
    creds = [
        issue_credential(
            authority, _key().public_key(), f"cav-{i}", "g", "p", "1", NOW - DAY, NOW + DAY, model="random"
        )
        for i in range(2)
    ]
    crl = tmp_path / "g.crl"
    rl1, changed = revoke(crl, authority, creds[0], NOW)
    assert changed and rl1.sequence == 1 and rl1.revoked == {credential_id(creds[0])}
    v1 = crl.read_bytes()
    assert revoke(crl, authority, creds[0], NOW)[1] is False and crl.read_bytes() == v1
    rl2, _ = revoke(crl, authority, creds[1], NOW + 1)
    assert rl2.sequence == 2 and len(rl2.revoked) == 2
    assert trust.load_revocations(crl) == rl2
    assert trust.load_revocations(crl) == rl2  # the same list again: nothing changes
    with pytest.raises(TrustError, match="not newer than the one held"):
        trust.load_revocations(v1)
    doc = json.loads(crl.read_text())
    doc["body"]["revoked"] = doc["body"]["revoked"][:1]
    with pytest.raises(TrustError, match="does not verify"):
        trust.load_revocations(json.dumps(doc).encode())
    with pytest.raises(TrustError, match="not by a trusted authority"):
        trust.load_revocations(sign_revocations(rogue, "g", 9, [], NOW).encode())
    with pytest.raises(TrustError, match="not strict JSON"):
        trust.load_revocations(b'{"body": {}, "body": {}, "signature": ""}')
    with pytest.raises(TrustError, match="issued by authority"):
        revoke(tmp_path / "x.crl", rogue, creds[0], NOW)
    assert read_revocations(crl, [authority.public_key()]).group == "g"


def test_a_cached_credential_is_still_checked_for_expiry_and_revocation(tmp_path):
    authority, member = _key(), _key()
    cred = issue_credential(authority, member.public_key(), "cav-1", "g", "p", "1", NOW - DAY, NOW + 10, model="random")
    identity = Identity(member, cred)
    trust = GroupTrust()
    trust.trust("g", authority.public_key())

    def msg(ts):
        return identity.sign(
            encode(Message("p", "1", "g", "cav-1", ts, (0.0,) * 6, np.zeros((1, 2, 4, 4), np.float16)))
        )

    assert trust.accept(msg(NOW), NOW).signed
    with pytest.raises(Refusal) as info:
        trust.accept(msg(NOW + 11), NOW + 11)
    assert info.value.reason == "expired"
    revoke(tmp_path / "g.crl", authority, cred, NOW)
    trust.load_revocations(tmp_path / "g.crl")
    with pytest.raises(Refusal) as info:
        trust.accept(msg(NOW + 1), NOW + 1)
    assert info.value.reason == "revoked"


def test_the_replay_cache_is_bounded_and_never_forgets_into_acceptance():
    authority, member = _key(), _key()
    identity = Identity(
        member, issue_credential(authority, member.public_key(), "cav-1", "g", "p", "1", 0, NOW + DAY, model="random")
    )
    trust = GroupTrust(window_s=0.2, skew_s=0.05, replay_capacity=3)
    trust.trust("g", authority.public_key())
    msgs = [
        identity.sign(
            encode(Message("p", "1", "g", "cav-1", NOW + 0.01 * i, (0.0,) * 6, np.zeros((1, 1, 2, 2), np.float16)))
        )
        for i in range(5)
    ]
    for m in msgs[:4]:
        trust.accept(m, NOW + 0.04)
    for m, reason in ((msgs[0], "stale"), (msgs[1], "replayed"), (msgs[3], "replayed")):
        with pytest.raises(Refusal) as info:  # the oldest was forgotten: anything that old is now stale
            trust.accept(m, NOW + 0.04)
        assert info.value.reason == reason
    trust.accept(msgs[4], NOW + 0.28)  # time moves on: the window's lower edge with it, past msgs[2]
    with pytest.raises(Refusal) as info:
        trust.accept(msgs[2], NOW + 0.04)  # and does not come back when the clock does
    assert info.value.reason == "stale"


# --------------------------------------------------------------------------- the verifier's steps


def _member_world(accept_unsigned=False):
    """A group ``g`` with one member ``cav-1``, and a receiver that trusts the group's authority."""
    authority, member = _key(), _key()
    identity = Identity(
        member,
        issue_credential(authority, member.public_key(), "cav-1", "g", "p", "1", NOW - DAY, NOW + DAY, model="random"),
    )
    trust = GroupTrust(accept_unsigned=accept_unsigned)
    trust.trust("g", authority.public_key())
    return authority, identity, trust


def _v1(group="g", sender="cav-1", timestamp=NOW, protocol=("p", "1")) -> bytes:
    return encode(Message(*protocol, group, sender, timestamp, (0.0,) * 6, np.ones((1, 2, 4, 4), np.float16)))


def test_open_checks_the_credential_and_leaves_the_message_and_its_signature_to_later_steps():
    _, identity, trust = _member_world()
    wire = _v1()
    signed = identity.sign(wire)
    opened = trust.open(signed, NOW)
    assert isinstance(opened, Opened) and opened.signed and opened.credential.member == "cav-1"
    assert bytes(opened.message) == wire
    trust.check_signature(opened)
    assert opened.decode().sender == "cav-1"
    prefix = signed[: identity.overhead - 64]
    forged = prefix + wire + _sign(_key(), prefix, wire)  # signed with a key that is not the credential's
    changed = prefix + wire[:-1] + bytes([wire[-1] ^ 1]) + signed[-64:]  # a payload byte changed in transit
    garbage = prefix + b"\xff" * len(wire) + bytes(64)  # no message at all, and no signature
    for data in (forged, changed, garbage):
        opened = trust.open(data, NOW)  # the credential is good: open lets it through
        assert opened.credential.member == "cav-1"
        with pytest.raises(Refusal) as info:
            trust.check_signature(opened)
        assert info.value.reason == "bad-signature" and info.value.sender == "cav-1"
        with pytest.raises(Refusal) as info:
            trust.verify(data, NOW)
        assert info.value.reason == "bad-signature"
    with pytest.raises(Refusal) as info:
        trust.open(garbage, NOW).decode()
    assert info.value.reason == "malformed" and info.value.sender == "cav-1"


def test_open_refuses_a_non_member_or_an_expired_credential_whatever_the_message_bytes():
    _, _, trust = _member_world()
    rogue, member = _key(), _key()
    for group in ("g", "h"):  # g: issued by another authority than g's; h: no authority trusted for h
        outsider = Identity(
            member,
            issue_credential(
                rogue, member.public_key(), "cav-9", group, "p", "1", NOW - DAY, NOW + DAY, model="random"
            ),
        )
        prefix = outsider.sign(_v1())[: outsider.overhead - 64]
        for data in (prefix + _v1(group), prefix + b"\xff" * 4096 + bytes(64)):
            with pytest.raises(Refusal) as info:
                trust.open(data, NOW)
            assert info.value.reason == "non-member" and info.value.sender == "cav-9"
    _, identity, trust = _member_world()
    with pytest.raises(Refusal) as info:
        trust.open(identity.sign(_v1()), NOW + 2 * DAY)
    assert info.value.reason == "expired"
    with pytest.raises(Refusal) as info:
        trust.open("not bytes", NOW)
    assert info.value.reason == "malformed"
    with pytest.raises(TrustError, match="now must be a finite number"):
        trust.open(identity.sign(_v1()), float("nan"))


def test_open_of_an_unsigned_message_needs_accept_unsigned_and_the_later_steps_pass_it():
    _, _, strict = _member_world()
    with pytest.raises(Refusal) as info:
        strict.open(_v1(), NOW)
    assert info.value.reason == "unsigned"
    _, _, lax = _member_world(accept_unsigned=True)
    opened = lax.open(_v1(sender="anyone"), NOW)
    assert opened.credential is None and not opened.signed and bytes(opened.message) == _v1(sender="anyone")
    lax.check_signature(opened)  # nothing to check
    msg = opened.decode()
    lax.check_claims(msg, None)  # nothing to compare with
    v = lax.fresh(msg, None, NOW)
    assert not v.signed and v.message.sender == "anyone"
    with pytest.raises(Refusal) as info:
        lax.open(b"\x00" * 20, NOW).decode()
    assert info.value.reason == "malformed" and info.value.sender is None


def test_check_claims_compares_the_message_with_its_credential():
    _, identity, trust = _member_world()
    cred = identity.credential
    trust.check_claims(decode(_v1()), cred)
    for wire, reason in (
        (_v1(group="h"), "wrong-group"),
        (_v1(protocol=("p", "2")), "wrong-protocol"),
        (_v1(protocol=("q", "1")), "wrong-protocol"),
        (_v1(sender="cav-2"), "sender-mismatch"),
    ):
        with pytest.raises(Refusal) as info:
            trust.check_claims(decode(wire), cred)
        assert info.value.reason == reason
        opened = trust.open(identity.sign(wire), NOW)  # a member's signature of a message that is not its own
        trust.check_signature(opened)
        with pytest.raises(Refusal) as info:
            trust.verify(identity.sign(wire), NOW)
        assert info.value.reason == reason


def test_fresh_refuses_stale_future_and_replayed_messages():
    _, identity, trust = _member_world()
    cred, msg = identity.credential, decode(_v1())
    v = trust.fresh(msg, cred, NOW)
    assert v.credential is cred and v.message is msg and v.key == ("g", "cav-1", NOW)
    for now, pending, reason in ((NOW + 1, (), "stale"), (NOW - 1, (), "future"), (NOW, {v.key}, "replayed")):
        with pytest.raises(Refusal) as info:
            trust.fresh(msg, cred, now, pending)
        assert info.value.reason == reason
    trust.admit([v], NOW)
    with pytest.raises(Refusal) as info:
        trust.fresh(msg, cred, NOW)
    assert info.value.reason == "replayed"
    lab = GroupTrust(window_s=None)
    assert lab.fresh(msg, cred, NOW + DAY).message is msg  # no freshness checks


def test_verify_is_the_composition_of_the_steps():
    _, identity, trust = _member_world()
    signed = identity.sign(_v1())
    opened = trust.open(signed, NOW)
    trust.check_signature(opened)
    msg = opened.decode()
    trust.check_claims(msg, opened.credential)
    by_steps, whole = trust.fresh(msg, opened.credential, NOW), trust.verify(signed, NOW)
    assert by_steps.key == whole.key and by_steps.credential == whole.credential
    assert by_steps.message.sender == whole.message.sender
    np.testing.assert_array_equal(by_steps.message.feature, whole.message.feature)
    cred, message = trust.authenticate(signed, NOW)
    assert cred == opened.credential and bytes(message) == bytes(opened.message)


def _property_world():
    authority, member, other = _key(), _key(), _key()

    def make(key, name):
        return Identity(
            key,
            issue_credential(
                authority,
                key.public_key(),
                name,
                "g",
                "p",
                "1",  # noqa: E731
                NOW - DAY,
                NOW + DAY,
                model="random",
            ),
        )

    a, b = make(member, "cav-1"), make(other, "cav-2")
    feature = np.random.default_rng(0).standard_normal((1, 2, 4, 4)).astype(np.float16)
    msg = lambda ident, name, ts: ident.sign(encode(Message("p", "1", "g", name, ts, (1.0,) * 6, feature)))  # noqa: E731
    return authority, msg(a, "cav-1", NOW), [msg(a, "cav-1", NOW - 0.01), msg(b, "cav-2", NOW)]


AUTHORITY, SIGNED, DONORS = _property_world()


def test_the_message_the_property_mutates_is_accepted():
    trust = GroupTrust()
    trust.trust("g", AUTHORITY.public_key())
    assert trust.accept(SIGNED, NOW).signed and all(trust.accept(d, NOW).signed for d in DONORS)


@st.composite
def mutations(draw):
    """A single-byte change, a truncation, an extension or a splice (with bytes of another signed message) of SIGNED."""
    n = len(SIGNED)
    kind = draw(st.sampled_from(["byte", "truncate", "extend", "splice"]))
    if kind == "byte":
        i = draw(st.integers(0, n - 1))
        v = draw(st.integers(0, 255).filter(lambda v: v != SIGNED[i]))
        return SIGNED[:i] + bytes([v]) + SIGNED[i + 1 :]
    if kind == "truncate":
        return SIGNED[: draw(st.integers(0, n - 1))]
    if kind == "extend":
        return SIGNED + draw(st.binary(min_size=1, max_size=80))
    donor = draw(st.sampled_from(DONORS))
    a = draw(st.integers(0, n - 1))
    b = draw(st.integers(a + 1, min(n, a + 400)))
    c = draw(st.integers(0, len(donor) - 1))
    out = SIGNED[:a] + donor[c : c + (b - a)] + SIGNED[b:]
    return out if out not in (SIGNED, *DONORS) else SIGNED[:-1]  # a splice that rebuilt a whole signed message is none


@settings(max_examples=300, deadline=None, derandomize=True)
@given(mutations())
def test_no_mutation_of_a_signed_message_is_accepted(data):
    fresh = GroupTrust()
    fresh.trust("g", AUTHORITY.public_key())
    with pytest.raises(Refusal) as info:
        fresh.accept(data, NOW)
    assert info.value.reason in REASONS


# --------------------------------------------------------------------------- the command line and the bench


def test_group_authority_credential_and_revoke_commands(world, tmp_path):
    runner = CliRunner()
    out = runner.invoke(app, ["group", "authority", "--group", "g1", "--out", str(tmp_path / "keys")])
    assert out.exit_code == 0, out.output
    authority, pub = tmp_path / "keys" / "g1-authority.pem", tmp_path / "keys" / "g1-authority.pub"
    assert authority.is_file() and pub.is_file() and "key id" in out.output
    out = runner.invoke(app, ["keys", "generate", "--out", str(tmp_path / "keys"), "--name", "cav-5"])
    assert out.exit_code == 0, out.output
    cred = tmp_path / "cav-5.cred"
    args = [
        "group",
        "credential",
        "--authority",
        str(authority),
        "--group",
        "g1",
        "--member",
        "cav-5",
        "--member-key",
        str(tmp_path / "keys" / "cav-5.pub"),
        "--out",
        str(cred),
    ]
    out = runner.invoke(app, [*args, "--pack", str(world["packs"]["g1"]), "--days", "2"])
    assert out.exit_code == 0, out.output
    c = read_credential(cred.read_bytes())
    assert (c.member, c.group, (c.protocol_id, c.protocol_version), c.model) == ("cav-5", "g1", PROTOCOL, "random")
    assert abs((c.not_after_ms - c.not_before_ms) / 1000 - 2 * DAY) < 1
    engine = Engine(
        threads=1, freshness_s=60.0
    )  # the real clock (the credential is valid now), a slow machine's window
    engine.load(world["packs"]["g1"])
    engine.trust_group("g1", pub)
    sender = Engine(threads=1)
    sender.load(world["packs"]["g1"])
    sender.identify("g1", tmp_path / "keys" / "cav-5.pem", cred)
    local = np.zeros((1, *LOCAL.shape), np.float32)
    _accepted(engine, sender.adapt("g1", local, sender="cav-5", pose=EGO), now=None)
    crl = tmp_path / "g1.crl"
    for seq in (1, 1):
        out = runner.invoke(
            app, ["group", "revoke", "--authority", str(authority), "--credential", str(cred), "--list", str(crl)]
        )
        assert out.exit_code == 0 and f"#{seq}" in out.output, out.output
    assert "already revoked" in out.output
    assert engine.load_revocations(crl).revoked == {c.id}
    assert _refusal(engine, sender.adapt("g1", local, sender="cav-5", pose=EGO), now=None).reason == "revoked"
    for extra, words in (
        (["--pack", str(world["packs"]["g2"])], "a pack of group 'g2', not 'g1'"),
        (["--protocol-id", "random", "--protocol-version", "1"], "--protocol-version and --model"),
        (["--pack", str(world["packs"]["g1"]), "--model", "m"], "not both"),
        (
            ["--protocol-id", "p", "--protocol-version", "1", "--model", "m", "--not-after", "yesterday"],
            "not an ISO 8601 time",
        ),
        (
            ["--protocol-id", "p", "--protocol-version", "1", "--model", "m", "--not-after", "2001-01-01"],
            "must be after not_before",
        ),
    ):
        out = runner.invoke(app, [*args, *extra])
        assert out.exit_code == 2 and words in out.output and "Traceback" not in out.output, out.output
    out = runner.invoke(
        app,
        [
            "group",
            "credential",
            "--authority",
            str(pub),
            "--group",
            "g1",
            "--member",
            "x",
            "--member-key",
            str(pub),
            "--protocol-id",
            "p",
            "--protocol-version",
            "1",
            "--model",
            "m",
            "--out",
            str(tmp_path / "x.cred"),
        ],
    )
    assert out.exit_code == 2 and "not an unencrypted PEM private key" in out.output


def test_bench_trust_reports_times_and_bytes(tmp_path):
    from stamp_deploy.runtime.trust_bench import trust_bench

    r = trust_bench(runs=3, first_runs=2, shape=(1, 4, 8, 8))
    assert r["bytes_added"] == r["signed_bytes"] - r["message_bytes"] < 300
    assert set(r["ms"]) == {"sign", "verify", "first_verify", "accept", "decode", "guard"} and all(
        v > 0 for v in r["ms"].values()
    )
    out = CliRunner().invoke(
        app, ["bench", "trust", "--runs", "3", "--first-runs", "2", "--json", str(tmp_path / "t.json")]
    )
    assert out.exit_code == 0, out.output
    saved = json.loads((tmp_path / "t.json").read_text())
    assert saved["shape"] == [1, 64, 64, 64] and saved["bytes_added"] < 300 and saved["cpu"]
