"""Authenticated wire messages: group credentials, signed envelopes, revocation lists (no torch).

In the manner of IEEE 1609.2 and ETSI TS 103 097 (ECDSA over NIST P-256 with
SHA-256, every primitive from the ``cryptography`` package): each collaboration
group has an *authority* key pair; the authority issues every admitted member a
*credential* (the member's public key, group, protocol id and version, the
model it runs and a validity period, signed by the authority) and may revoke it in a signed
*revocation list*. A member signs every message it broadcasts; the signature
and its credential travel with the message in a *signed envelope* around the
version-1 message of :mod:`stamp_deploy.runtime.message`. A receiver
(:class:`GroupTrust`) checks the credential against the group's authority key,
the signature against the credential, the message's group, protocol and sender
against the credential, its freshness and that it was not seen before, and
refuses anything else with a :class:`Refusal` whose ``reason`` says why.

All multi-byte integers are little-endian, as in the message itself.
Signatures are ECDSA P-256 with SHA-256 in the fixed-width form ``r || s``
(two 32-byte big-endian integers, 64 bytes), with ``s <= n/2`` (*low S*, ``n``
the order of the curve): writers normalise ``s`` and readers refuse a high
``s``, so a signed byte string has exactly one valid signature and no third
party can derive a second valid encoding of it. An *authority key id* is the
first 8 bytes of SHA-256 of the authority's public key as DER
SubjectPublicKeyInfo (uncompressed point, what ``openssl ec -pubout -outform
DER`` writes): the HashedId8 of IEEE 1609.2.

Credential (format version 2)
=============================

::

    offset  size     content
    0       4        magic: the ASCII bytes "STCR"
    4       1        version: 2 (:data:`CREDENTIAL_VERSION`); a reader refuses others
    5       1 + n1   member: n1 (unsigned 8-bit, 1..255), then n1 bytes of UTF-8: the member's id,
                     which is its messages' ``sender``
    .       1 + n2   group, the same way
    .       1 + n3   protocol_id, the same way
    .       1 + n4   protocol_version, the same way
    .       1 + n5   model, the same way: the model the member runs (its pack's agent ref, the
                     manifest's ``agent.ref``), as the authority admitted it; the receiving guard
                     judges its messages by that model's calibration
    .       33       the member's public key: a SEC1 compressed P-256 point (0x02 or 0x03, then x)
    .       8        not_before: signed 64-bit integer, milliseconds since the Unix epoch (UTC)
    .       8        not_after: the same; not_before <= not_after
    .       8        the authority key id
    .       64       the authority's signature (r || s, low S) over every preceding byte

A credential is ``131 + n1 + n2 + n3 + n4 + n5`` bytes long, nothing may follow its
signature, and its strings are valid UTF-8 (no lone surrogates). It is valid
at time ``t`` when ``not_before <= t <= not_after`` (``t`` in milliseconds).
Its *id* (:func:`credential_id`, what a revocation list names) is the SHA-256
(hex) of the credential without its signature: the content the authority
signed, so that revoking a credential revokes every signature of it.

Signed message envelope (format version 1)
==========================================

::

    offset      size  content
    0           4     magic: the ASCII bytes "STSG"
    4           1     version: 1 (:data:`ENVELOPE_VERSION`); a reader refuses others
    5           2     L, the credential's length: unsigned 16-bit integer
    7           L     the sender's credential
    7 + L       M     a version-1 wire message, exactly as :mod:`stamp_deploy.runtime.message` specifies
    7 + L + M   64    the sender's signature (r || s, low S) by its credential's key over every preceding byte

A version-1 message starts with its header length, an unsigned 64-bit integer
of at most 64 KiB, so its bytes 3 to 7 are zero; the envelope's byte 3 (``G``)
is not, so the first 4 bytes tell the two apart (:func:`is_signed`). The
envelope adds ``71 + L`` bytes to the message (254 for a credential with
52 bytes of strings, a zoo agent's ref among them). M is what remains after the credential and before the
signature, and must be a whole valid message.

Revocation list (format version 1)
==================================

A JSON file (UTF-8, strict: no duplicate keys, no NaN) holding exactly
``{"body": BODY, "signature": SIG}``. BODY is an object with exactly these keys:

====================  ===========================================================
``format``            ``"stamp-revocations"``
``version``           ``1``
``group``             the group, a string of 1..255 UTF-8 bytes
``authority``         the authority key id, 16 lowercase hex digits
``sequence``          an integer, 1 .. 2**53 - 1: each list the authority issues
                      for a group has a higher one
``issued_ms``         when it was issued: an integer, milliseconds since the Unix
                      epoch, 0 .. 2**53 - 1
``revoked``           an array of distinct credential ids (64 lowercase hex digits)
====================  ===========================================================

SIG is the authority's signature (r || s, low S) as 128 lowercase hex digits
over the *canonical* bytes of BODY: the RFC 8785 (JCS) form, which for this
body is ``json.dumps(body, sort_keys=True, separators=(",", ":"),
ensure_ascii=False)`` in UTF-8 (keys sorted, no whitespace). A receiver
verifies it against the authority key it trusts for the group; a list with a
higher sequence number than the one held replaces it, the same list again
changes nothing, and a lower sequence number (or the same number with other
content) is refused.

Verifying a message
===================

:meth:`GroupTrust.verify` checks, in this order, and raises :class:`Refusal`
with the first reason that applies (:data:`REASONS`):

1. envelope parse (``malformed``); bytes without the envelope's magic are an
   unsigned version-1 message: refused (``unsigned``) unless the verifier was
   told to accept them, then decoded (``malformed``) and checked from step 10;
2. credential parse (``bad-credential``);
3. an authority trusted for the credential's group, with its key id
   (``non-member``: no authority trusted for that group, or the credential was
   issued by another authority);
4. the credential's signature by that authority (``bad-credential``);
5. its validity at the receiver's ``now`` (``expired``, ``not-yet-valid``);
6. not revoked by the group's revocation list (``revoked``);
7. the message's signature by the credential's key (``bad-signature``);
8. the version-1 message decodes (``malformed``);
9. its header's group, protocol id and version and sender equal the
   credential's (``wrong-group``, ``wrong-protocol``, ``sender-mismatch``);
10. freshness, unless disabled: accepted iff ``now - window - skew <=
    timestamp <= now + skew`` (``stale``, ``future``);
11. not seen before (``replayed``): the same group, sender and timestamp.

Credentials that passed steps 2 to 4 are cached (by their bytes), so a steady
sender costs one ECDSA verification per message; steps 5 and 6 run every time.
The replay cache holds the (group, sender, timestamp) of accepted messages
until they fall out of the freshness window, and at most ``replay_capacity``
of them: when full, the oldest is dropped and the window's lower edge moves
past it, so a dropped message is refused as stale, never accepted twice. The
lower edge never moves back, even if ``now`` does.
"""

from __future__ import annotations

import datetime
import heapq
import json
import math
import numbers
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Container, Iterable, Sequence

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, utils

from ..atomic import write_text
from .message import Message, MessageError, decode
from .wire import show, strict_json

__all__ = [
    "CREDENTIAL_VERSION",
    "ENVELOPE_VERSION",
    "REVOCATIONS_VERSION",
    "REASONS",
    "FRESHNESS_WINDOW_S",
    "CLOCK_SKEW_S",
    "is_fresh",
    "TrustError",
    "Refusal",
    "Credential",
    "Identity",
    "RevocationList",
    "Verified",
    "GroupTrust",
    "authority_key_id",
    "load_public_key",
    "load_private_key",
    "issue_credential",
    "read_credential",
    "credential_id",
    "is_signed",
    "envelope_overhead",
    "read_revocations",
    "sign_revocations",
    "revoke",
]

CREDENTIAL_MAGIC = b"STCR"
CREDENTIAL_VERSION = 2  # 2: the credential names the member's model (1 did not)
ENVELOPE_MAGIC = b"STSG"
ENVELOPE_VERSION = 1
REVOCATIONS_FORMAT = "stamp-revocations"
REVOCATIONS_VERSION = 1
MAX_REVOCATIONS_BYTES = 16 * 1024 * 1024

KEY_ID_BYTES = 8
SIGNATURE_BYTES = 64
POINT_BYTES = 33
_TIME = 8  # bytes of not_before / not_after
_ENVELOPE_PREFIX = 7  # magic, version, credential length
_MIN_CREDENTIAL = 4 + 1 + 5 * 2 + POINT_BYTES + 2 * _TIME + KEY_ID_BYTES + SIGNATURE_BYTES  # five 1-byte strings
_MAX_SAFE = 2**53 - 1
FRESHNESS_WINDOW_S = 0.2  # how old a message may be, by default
CLOCK_SKEW_S = 0.05  # the clock skew allowed both ways, by default
_N = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551  # the order of P-256
_STRINGS = ("member", "group", "protocol_id", "protocol_version", "model")
_BODY_KEYS = ("format", "version", "group", "authority", "sequence", "issued_ms", "revoked")

REASONS = {
    "malformed": "the bytes are not a well-formed signed envelope or message",
    "unsigned": "an unsigned (version-1) message, and the receiver accepts only signed ones",
    "bad-credential": "the credential does not parse, or its authority signature does not verify",
    "non-member": "no authority is trusted for the credential's group, or another authority issued it",
    "expired": "the credential's validity ended before now",
    "not-yet-valid": "the credential's validity starts after now",
    "revoked": "the group's revocation list names the credential",
    "bad-signature": "the message's signature does not verify against the sender's credential",
    "wrong-group": "the message's group is not the credential's (or the receiver's pack's)",
    "wrong-protocol": "the message's protocol id or version is not the credential's (or the receiver's pack's)",
    "sender-mismatch": "the message's sender is not the credential's member",
    "stale": "the message is older than the freshness window",
    "future": "the message's timestamp is ahead of the receiver's clock by more than the allowed skew",
    "replayed": "a message of the same group, sender and timestamp was accepted before",
}


class TrustError(ValueError):
    """A key, credential request or revocation list that cannot be used; the text says what and where."""


class Refusal(MessageError):
    """A received message refused: ``reason`` is a code of :data:`REASONS`, the text says what is wrong.

    ``sender`` and ``group`` are what the message claims, when that much could be read (else None)."""

    def __init__(self, reason: str, text: str, sender: str | None = None, group: str | None = None):
        super().__init__(text)
        self.reason, self.text, self.sender, self.group = reason, text, sender, group


# --------------------------------------------------------------------------- keys


def load_public_key(source: Any) -> ec.EllipticCurvePublicKey:
    """A P-256 public key from a PEM file path, PEM bytes or a key object."""
    if isinstance(source, ec.EllipticCurvePublicKey):
        key = source
    else:
        data, where = _read_source(source, "public key")
        try:
            key = serialization.load_pem_public_key(data)
        except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
            raise TrustError(f"{where}: not a PEM public key ({_first_line(exc)})") from None
    if not isinstance(key, ec.EllipticCurvePublicKey) or not isinstance(key.curve, ec.SECP256R1):
        raise TrustError(f"{_where(source, 'public key')}: not a P-256 (secp256r1) key; make one with "
                         "`stamp group authority` or `stamp keys generate`")
    return key


def load_private_key(source: Any) -> ec.EllipticCurvePrivateKey:
    """A P-256 private key from an unencrypted PEM file path, PEM bytes or a key object."""
    if isinstance(source, ec.EllipticCurvePrivateKey):
        key = source
    else:
        data, where = _read_source(source, "private key")
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
            raise TrustError(f"{where}: not an unencrypted PEM private key ({_first_line(exc)})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(key.curve, ec.SECP256R1):
        raise TrustError(f"{_where(source, 'private key')}: not a P-256 (secp256r1) key; make one with "
                         "`stamp group authority` or `stamp keys generate`")
    return key


def authority_key_id(public_key: ec.EllipticCurvePublicKey) -> bytes:
    """The first 8 bytes of SHA-256 of the key's DER SubjectPublicKeyInfo (IEEE 1609.2's HashedId8)."""
    der = public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return _sha256(der)[:KEY_ID_BYTES]


def _read_source(source: Any, what: str) -> tuple[bytes, str]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), f"the {what} given"
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such {what} file")
        return path.read_bytes(), str(path)
    raise TrustError(f"a {what} must be a PEM file path, PEM bytes or a key object, got {type(source).__name__}")


def _where(source: Any, what: str) -> str:
    return str(source) if isinstance(source, (str, Path)) else f"the {what} given"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


def _sha256(*parts: Any) -> bytes:
    h = hashes.Hash(hashes.SHA256())
    for p in parts:
        h.update(p)
    return h.finalize()


def _sign(key: ec.EllipticCurvePrivateKey, *parts: Any) -> bytes:
    """ECDSA P-256 SHA-256 over the concatenation of ``parts``, as 64 bytes r || s with low S."""
    der = key.sign(_sha256(*parts), ec.ECDSA(utils.Prehashed(hashes.SHA256())))
    r, s = utils.decode_dss_signature(der)
    s = min(s, _N - s)  # (r, n - s) verifies as well: write the low one, accept only it
    return r.to_bytes(32, "big") + s.to_bytes(32, "big")


def _verifies(key: ec.EllipticCurvePublicKey, signature: bytes, data: Any) -> bool:
    """Whether the 64-byte low-S ``signature`` is ``key``'s over ``data`` (bytes or a memoryview)."""
    r, s = int.from_bytes(signature[:32], "big"), int.from_bytes(signature[32:], "big")
    if not (0 < r < _N and 0 < s <= _N // 2):
        return False
    try:
        key.verify(utils.encode_dss_signature(r, s), data, ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        return False
    return True


# --------------------------------------------------------------------------- credentials


@dataclass(frozen=True)
class Credential:
    """A parsed, well-formed credential (its authority signature is checked by :class:`GroupTrust`)."""

    member: str
    group: str
    protocol_id: str
    protocol_version: str
    model: str  # the model the member runs (its pack's agent ref)
    public_key: bytes  # SEC1 compressed point, 33 bytes
    not_before_ms: int
    not_after_ms: int
    authority_key_id: bytes  # 8 bytes
    signature: bytes  # 64 bytes r || s
    id: str  # credential_id: SHA-256 hex of the bytes before the signature
    raw: bytes = field(repr=False)

    @property
    def signed_bytes(self) -> bytes:
        """The bytes the authority signed: everything before the signature."""
        return self.raw[:-SIGNATURE_BYTES]

    def validity_problem(self, now: float) -> tuple[str, str] | None:
        """``(reason, text)`` when the credential is not valid at ``now`` (seconds since the epoch), else None."""
        t = now * 1000.0
        if t < self.not_before_ms:
            return "not-yet-valid", (f"credential {self.id[:16]} of {self.member!r} is valid from "
                                     f"{_iso(self.not_before_ms)}, after now ({_iso(t)})")
        if t > self.not_after_ms:
            return "expired", f"credential {self.id[:16]} of {self.member!r} expired at {_iso(self.not_after_ms)} (now {_iso(t)})"
        return None


def issue_credential(authority_private_key: Any, member_public_key: Any, member: str, group: str, protocol_id: str,
                     protocol_version: str, not_before: float, not_after: float, *, model: str) -> bytes:
    """A credential (bytes, see the module docstring) for ``member``'s key, signed by the group's authority.

    The keys are key objects, PEM bytes or PEM file paths; ``not_before`` and
    ``not_after`` are seconds since the Unix epoch (stored as milliseconds); ``model`` is the model the member
    runs (its pack's agent ref)."""
    authority = load_private_key(authority_private_key)
    point = load_public_key(member_public_key).public_bytes(serialization.Encoding.X962,
                                                            serialization.PublicFormat.CompressedPoint)
    parts = [CREDENTIAL_MAGIC, bytes([CREDENTIAL_VERSION])]
    for name, value in zip(_STRINGS, (member, group, protocol_id, protocol_version, model)):
        parts.append(_string_field(name, value))
    start, end = _ms("not_before", not_before), _ms("not_after", not_after)
    if end <= start:
        raise TrustError(f"not_after ({_iso(end)}) must be after not_before ({_iso(start)})")
    parts += [point, start.to_bytes(_TIME, "little", signed=True), end.to_bytes(_TIME, "little", signed=True),
              authority_key_id(authority.public_key())]
    body = b"".join(parts)
    return body + _sign(authority, body)


def _string_field(name: str, value: Any) -> bytes:
    if not isinstance(value, str):
        raise TrustError(f"credential {name} must be a string, got {type(value).__name__}")
    try:
        raw = value.encode("utf-8")
    except UnicodeEncodeError:
        raise TrustError(f"credential {name} is not valid Unicode (lone surrogate): {show(value)}") from None
    if not 1 <= len(raw) <= 255:
        raise TrustError(f"credential {name} must be 1 to 255 bytes of UTF-8, got {len(raw)}: {show(value)}")
    return bytes([len(raw)]) + raw


def _ms(name: str, seconds: Any) -> int:
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        raise TrustError(f"{name} must be a finite number of seconds since the epoch, got {show(seconds)}")
    ms = int(round(seconds * 1000.0))
    if abs(ms) > 2**63 - 1:
        raise TrustError(f"{name} is out of range: {show(seconds)}")
    return ms


def read_credential(data: Any) -> Credential:
    """The credential in ``data``, parsed strictly (every length, no trailing bytes); any problem raises
    :class:`Refusal` with reason ``bad-credential``. Its authority signature is not checked here."""
    try:
        raw = bytes(memoryview(data))
    except (TypeError, ValueError):
        raise Refusal("bad-credential", f"a credential must be bytes, got {type(data).__name__}") from None
    if len(raw) < _MIN_CREDENTIAL:
        _bad(f"credential is {len(raw)} bytes, shorter than the smallest credential ({_MIN_CREDENTIAL})")
    if raw[:4] != CREDENTIAL_MAGIC:
        _bad(f"credential must start with {CREDENTIAL_MAGIC!r}, got {show(raw[:4])}")
    if raw[4] != CREDENTIAL_VERSION:
        _bad(f"unknown credential version {raw[4]} (this reader knows {CREDENTIAL_VERSION}"
             f"{'; a version-1 credential names no model: issue it again' if raw[4] == 1 else ''})")
    pos, strings = 5, []
    for name in _STRINGS:
        n = raw[pos]
        if n == 0:
            _bad(f"credential {name} is empty")
        if pos + 1 + n > len(raw):
            _bad(f"credential {name} ({n} bytes) runs past the end of the credential")
        try:
            strings.append(raw[pos + 1 : pos + 1 + n].decode("utf-8"))
        except UnicodeDecodeError as exc:
            _bad(f"credential {name} is not valid UTF-8: {exc}")
        pos += 1 + n
    rest = len(raw) - pos
    want = POINT_BYTES + 2 * _TIME + KEY_ID_BYTES + SIGNATURE_BYTES
    if rest != want:
        _bad(f"credential has {rest} bytes after its strings, expected exactly {want} "
             f"(key, validity, authority key id, signature)")
    point = raw[pos : pos + POINT_BYTES]
    if point[0] not in (2, 3):
        _bad(f"credential public key must be a compressed P-256 point (first byte 2 or 3), got {point[0]}")
    pos += POINT_BYTES
    start = int.from_bytes(raw[pos : pos + _TIME], "little", signed=True)
    end = int.from_bytes(raw[pos + _TIME : pos + 2 * _TIME], "little", signed=True)
    if end < start:
        _bad(f"credential validity ends ({_iso(end)}) before it starts ({_iso(start)})")
    pos += 2 * _TIME
    key_id = raw[pos : pos + KEY_ID_BYTES]
    signature = raw[pos + KEY_ID_BYTES :]
    member, group, protocol_id, protocol_version, model = strings
    return Credential(member, group, protocol_id, protocol_version, model, point, start, end, key_id, signature,
                      _sha256(raw[:-SIGNATURE_BYTES]).hex(), raw)


def _bad(text: str):
    raise Refusal("bad-credential", text)


def credential_id(data: Any) -> str:
    """The id a revocation list names a credential by: SHA-256 (hex) of its bytes before the signature."""
    return read_credential(data).id


def _iso(ms: float) -> str:
    try:
        return datetime.datetime.fromtimestamp(ms / 1000.0, datetime.timezone.utc).isoformat(timespec="milliseconds")
    except (OverflowError, OSError, ValueError):
        return f"{ms:.0f} ms since the epoch"


# --------------------------------------------------------------------------- the signed envelope


def is_signed(data: Any) -> bool:
    """Whether ``data`` starts as a signed envelope (else it is read as a version-1 message)."""
    return bytes(memoryview(data)[:4]) == ENVELOPE_MAGIC


def envelope_overhead(credential: bytes) -> int:
    """The bytes the envelope adds to a message signed with ``credential``."""
    return _ENVELOPE_PREFIX + len(credential) + SIGNATURE_BYTES


class Identity:
    """A member's private key and its credential: signs the messages it broadcasts."""

    def __init__(self, private_key: Any, credential: bytes):
        self.private_key = load_private_key(private_key)
        try:
            self.credential = read_credential(credential)
        except Refusal as exc:
            raise TrustError(f"credential: {exc}") from None
        own = self.private_key.public_key().public_bytes(serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint)
        if own != self.credential.public_key:
            raise TrustError(f"credential {self.credential.id[:16]} of {self.credential.member!r} is for another key "
                             "than this private key")
        self._prefix = ENVELOPE_MAGIC + bytes([ENVELOPE_VERSION]) + len(self.credential.raw).to_bytes(2, "little") \
            + self.credential.raw

    @classmethod
    def load(cls, private_key_path: str | Path, credential_path: str | Path) -> "Identity":
        path = Path(credential_path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such credential file (issue one with `stamp group credential`)")
        try:
            return cls(private_key_path, path.read_bytes())
        except TrustError as exc:
            raise TrustError(f"{path}: {exc}") from None

    @property
    def overhead(self) -> int:
        """Bytes :meth:`sign` adds to a message."""
        return len(self._prefix) + SIGNATURE_BYTES

    def sign(self, wire: bytes) -> bytes:
        """The signed envelope of the version-1 message ``wire``. The message's group, protocol and sender
        must be the credential's, or every receiver refuses it (the engine checks before it signs)."""
        return b"".join((self._prefix, wire, _sign(self.private_key, self._prefix, wire)))


@dataclass(frozen=True)
class _Envelope:
    credential: bytes
    message: memoryview
    signed: memoryview
    signature: bytes


def _open_envelope(data: bytes) -> _Envelope:
    view = memoryview(data)
    total = len(view)
    if total < _ENVELOPE_PREFIX + _MIN_CREDENTIAL + 8 + SIGNATURE_BYTES:
        raise Refusal("malformed", f"signed message is {total} bytes, shorter than the smallest one")
    if view[4] != ENVELOPE_VERSION:
        raise Refusal("malformed", f"unknown signed envelope version {view[4]} (this reader knows {ENVELOPE_VERSION})")
    n = int.from_bytes(view[5:7], "little")
    end = _ENVELOPE_PREFIX + n
    if end + 8 + SIGNATURE_BYTES > total:
        raise Refusal("malformed", f"credential length {n} leaves no room for a message and its signature "
                                   f"in {total} bytes")
    return _Envelope(bytes(view[_ENVELOPE_PREFIX:end]), view[end : total - SIGNATURE_BYTES],
                     view[: total - SIGNATURE_BYTES], bytes(view[total - SIGNATURE_BYTES :]))


# --------------------------------------------------------------------------- revocation lists


@dataclass(frozen=True)
class RevocationList:
    """A verified revocation list of one group's authority."""

    group: str
    authority: str  # key id, hex
    sequence: int
    issued_ms: int
    revoked: frozenset[str]

    def body(self) -> dict:
        return {"format": REVOCATIONS_FORMAT, "version": REVOCATIONS_VERSION, "group": self.group,
                "authority": self.authority, "sequence": self.sequence, "issued_ms": self.issued_ms,
                "revoked": sorted(self.revoked)}


def _canonical(body: dict) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def sign_revocations(authority_private_key: Any, group: str, sequence: int, revoked: Iterable[str],
                     issued: float) -> str:
    """A revocation list's file text (see the module docstring), signed by the authority."""
    key = load_private_key(authority_private_key)
    rl = RevocationList(group, authority_key_id(key.public_key()).hex(), sequence, _ms("issued", issued), frozenset(revoked))
    body = _check_body(rl.body(), "revocation list")
    return json.dumps({"body": body, "signature": _sign(key, _canonical(body)).hex()}, indent=2, ensure_ascii=False) + "\n"


def read_revocations(source: Any, authority_public_keys: Sequence[Any]) -> RevocationList:
    """The revocation list in ``source`` (a path, or the file's bytes), verified against the one of
    ``authority_public_keys`` whose key id it names; any problem raises :class:`TrustError`."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        where = str(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such revocation list")
        if path.stat().st_size > MAX_REVOCATIONS_BYTES:
            raise TrustError(f"{path}: {path.stat().st_size} bytes, over the {MAX_REVOCATIONS_BYTES} byte limit")
        data = path.read_bytes()
    else:
        where, data = "revocation list", bytes(memoryview(source))
    try:
        doc = strict_json(data.decode("utf-8"), where)
    except UnicodeDecodeError as exc:
        raise TrustError(f"{where}: not UTF-8 ({exc})") from None
    except MessageError as exc:
        raise TrustError(str(exc)) from None
    if not isinstance(doc, dict) or sorted(doc) != ["body", "signature"]:
        raise TrustError(f"{where}: must be a JSON object with exactly the keys body and signature")
    body = _check_body(doc["body"], where)
    sig = doc["signature"]
    if not isinstance(sig, str) or len(sig) != 2 * SIGNATURE_BYTES or not _is_hex(sig):
        raise TrustError(f"{where}: signature must be {2 * SIGNATURE_BYTES} lowercase hex digits")
    keys = {authority_key_id(k).hex(): k for k in (load_public_key(k) for k in authority_public_keys)}
    if body["authority"] not in keys:
        raise TrustError(f"{where}: signed by authority {body['authority']} of group {body['group']!r}, not by a "
                         f"trusted authority of that group ({', '.join(sorted(keys)) or 'none trusted'})")
    if not _verifies(keys[body["authority"]], bytes.fromhex(sig), _canonical(body)):
        raise TrustError(f"{where}: the signature does not verify against authority {body['authority']} "
                         f"(the list was changed, or signed by another key)")
    return RevocationList(body["group"], body["authority"], body["sequence"], body["issued_ms"], frozenset(body["revoked"]))


def _is_hex(text: str) -> bool:
    return all(c in "0123456789abcdef" for c in text)


def _check_body(body: Any, where: str) -> dict:
    if not isinstance(body, dict) or set(body) != set(_BODY_KEYS):
        got = sorted(body) if isinstance(body, dict) else type(body).__name__
        raise TrustError(f"{where}: body must be an object with exactly the keys {', '.join(_BODY_KEYS)}, got {show(got)}")
    if body["format"] != REVOCATIONS_FORMAT:
        raise TrustError(f"{where}: format must be {REVOCATIONS_FORMAT!r}, got {show(body['format'])}")
    if type(body["version"]) is not int or body["version"] != REVOCATIONS_VERSION:
        raise TrustError(f"{where}: unknown version {show(body['version'])} (this reader knows {REVOCATIONS_VERSION})")
    group = body["group"]
    if not isinstance(group, str) or not 1 <= len(group.encode("utf-8", "surrogatepass")) <= 255 or not _utf8(group):
        raise TrustError(f"{where}: group must be a string of 1 to 255 UTF-8 bytes, got {show(group)}")
    a = body["authority"]
    if not isinstance(a, str) or len(a) != 2 * KEY_ID_BYTES or not _is_hex(a):
        raise TrustError(f"{where}: authority must be {2 * KEY_ID_BYTES} lowercase hex digits, got {show(a)}")
    for key, lo in (("sequence", 1), ("issued_ms", 0)):
        v = body[key]
        if type(v) is not int or not lo <= v <= _MAX_SAFE:
            raise TrustError(f"{where}: {key} must be an integer in {lo}..2**53-1, got {show(v)}")
    revoked = body["revoked"]
    if not isinstance(revoked, list) or any(not isinstance(r, str) or len(r) != 64 or not _is_hex(r) for r in revoked):
        raise TrustError(f"{where}: revoked must be an array of credential ids (64 lowercase hex digits)")
    if len(set(revoked)) != len(revoked):
        raise TrustError(f"{where}: revoked names a credential more than once")
    return body


def _utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def revoke(list_path: str | Path, authority_private_key: Any, credential: bytes, now: float) -> tuple[RevocationList, bool]:
    """Add ``credential`` to the revocation list at ``list_path`` (created when missing), signed by its group's
    authority with the next sequence number and written atomically. Returns the list and whether it changed
    (False: the credential was revoked already, the file is left as it is)."""
    key = load_private_key(authority_private_key)
    try:
        cred = read_credential(credential)
    except Refusal as exc:
        raise TrustError(f"credential: {exc}") from None
    own = authority_key_id(key.public_key())
    if cred.authority_key_id != own:
        raise TrustError(f"credential {cred.id[:16]} of {cred.member!r} was issued by authority {cred.authority_key_id.hex()}, "
                         f"not by this key ({own.hex()})")
    path = Path(list_path)
    if path.exists():
        old = read_revocations(path, [key.public_key()])
        if old.group != cred.group:
            raise TrustError(f"{path}: a revocation list of group {old.group!r}, the credential is of group {cred.group!r}")
        if cred.id in old.revoked:
            return old, False
        sequence, revoked = old.sequence + 1, old.revoked | {cred.id}
    else:
        sequence, revoked = 1, frozenset({cred.id})
    write_text(path, sign_revocations(key, cred.group, sequence, revoked, now))
    return read_revocations(path, [key.public_key()]), True


# --------------------------------------------------------------------------- the verifier


@dataclass(frozen=True, eq=False)
class Verified:
    """A message that passed :meth:`GroupTrust.verify`: the message, its sender's credential (None: unsigned)."""

    message: Message
    credential: Credential | None
    key: tuple[str, str, float]  # (group, sender, timestamp): what the replay cache remembers

    @property
    def signed(self) -> bool:
        return self.credential is not None


@dataclass(frozen=True)
class _Checked:
    credential: Credential
    public_key: ec.EllipticCurvePublicKey


def is_fresh(timestamp: float, now: float, window_s: float = FRESHNESS_WINDOW_S, skew_s: float = CLOCK_SKEW_S) -> bool:
    """The freshness rule of step 10: ``now - window - skew <= timestamp <= now + skew``."""
    return now - window_s - skew_s <= timestamp <= now + skew_s


class GroupTrust:
    """What a receiver trusts: each group's authority keys and revocation lists, and its freshness rules.

    ``window_s``: how old a message may be (None: no freshness and no replay
    checks, for a lab replaying recorded traffic); ``skew_s``: the clock skew
    allowed both ways; ``accept_unsigned``: read version-1 messages without an
    envelope. ``replay_capacity`` and ``credential_capacity`` bound the caches.
    Thread-safe.
    """

    def __init__(self, window_s: float | None = FRESHNESS_WINDOW_S, skew_s: float = CLOCK_SKEW_S, accept_unsigned: bool = False,
                 replay_capacity: int = 65536, credential_capacity: int = 4096):
        for name, v in (("window_s", window_s), ("skew_s", skew_s)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0):
                raise TrustError(f"{name} must be a finite number >= 0, got {show(v)}")
        for name, v in (("replay_capacity", replay_capacity), ("credential_capacity", credential_capacity)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TrustError(f"{name} must be an integer >= 1, got {show(v)}")
        self.window_s = None if window_s is None else float(window_s)
        self.skew_s = float(skew_s)
        self.accept_unsigned = bool(accept_unsigned)
        self.replay_capacity, self.credential_capacity = replay_capacity, credential_capacity
        self._authorities: dict[str, dict[bytes, ec.EllipticCurvePublicKey]] = {}
        self._revocations: dict[tuple[str, str], RevocationList] = {}
        self._checked: dict[bytes, _Checked] = {}
        self._seen: dict[tuple[str, str, float], None] = {}
        self._heap: list[tuple[float, tuple[str, str, float]]] = []
        self._horizon = -math.inf  # no message older than this is accepted: the replay cache forgot them
        self._lock = threading.RLock()

    # -- configuration -------------------------------------------------------------------
    def trust(self, group: str, authority_public_key: Any) -> str:
        """Trust ``authority_public_key`` (a key, PEM bytes or a PEM path) to issue ``group``'s credentials;
        returns its key id (hex). A group may have several authority keys (a key rollover)."""
        if not isinstance(group, str) or not group:
            raise TrustError(f"group must be a non-empty string, got {show(group)}")
        key = load_public_key(authority_public_key)
        key_id = authority_key_id(key)
        with self._lock:
            self._authorities.setdefault(group, {})[key_id] = key
            self._checked.clear()  # verified against the keys trusted before
        return key_id.hex()

    @property
    def groups(self) -> dict[str, list[str]]:
        """``{group: [authority key id (hex), ...]}``."""
        with self._lock:
            return {g: sorted(k.hex() for k in keys) for g, keys in self._authorities.items()}

    def load_revocations(self, source: Any) -> RevocationList:
        """Load a revocation list (path or bytes) of a trusted group's authority. A newer sequence replaces the
        one held for that group and authority; the same list again is a no-op; an older one is refused."""
        with self._lock:
            keys = [k for keys in self._authorities.values() for k in keys.values()]
            rl = read_revocations(source, keys)
            if rl.group not in self._authorities or bytes.fromhex(rl.authority) not in self._authorities[rl.group]:
                raise TrustError(f"revocation list of group {rl.group!r} is signed by authority {rl.authority}, which "
                                 f"this receiver does not trust for that group (Engine.trust_group)")
            held = self._revocations.get((rl.group, rl.authority))
            if held is not None and (rl.sequence < held.sequence or (rl.sequence == held.sequence and rl != held)):
                raise TrustError(f"revocation list #{rl.sequence} of group {rl.group!r} is not newer than the one held "
                                 f"(#{held.sequence}); refusing to roll back")
            self._revocations[(rl.group, rl.authority)] = rl
            return rl

    def revocations(self, group: str) -> list[RevocationList]:
        with self._lock:
            return [rl for (g, _), rl in self._revocations.items() if g == group]

    # -- verification --------------------------------------------------------------------
    def verify(self, data: Any, now: float, pending: Container[tuple] = ()) -> Verified:
        """Check one received message at time ``now`` (seconds since the epoch, the receiver's clock) in the
        order of the module docstring; ``pending``: replay keys accepted earlier in the same frame. Raises
        :class:`Refusal`; remembers nothing (:meth:`admit` does)."""
        data = _input(data, now)
        if not is_signed(data):
            if not self.accept_unsigned:
                raise Refusal("unsigned", "message is not signed (no signed envelope: a version-1 message, or not a "
                                          "stamp message); only signed messages are accepted (accept_unsigned=False)")
            try:
                msg = decode(data)
            except MessageError as exc:
                raise Refusal("malformed", f"malformed message: {exc}") from None
            return self._fresh(msg, None, now, pending)
        cred, message = self._authenticate(data, now)
        try:
            msg = decode(message)
        except MessageError as exc:
            raise Refusal("malformed", f"malformed message from {cred.member!r}: {exc}", cred.member, cred.group) from None
        for reason, what, got, want in (
            ("wrong-group", "group", msg.group, cred.group),
            ("wrong-protocol", "protocol", (msg.protocol_id, msg.protocol_version), (cred.protocol_id, cred.protocol_version)),
            ("sender-mismatch", "sender", msg.sender, cred.member),
        ):
            if got != want:
                raise Refusal(reason, f"message from {msg.sender!r} claims {what} {_show(got)}, its credential "
                                      f"{cred.id[:16]} is for {_show(want)}", msg.sender, msg.group)
        return self._fresh(msg, cred, now, pending)

    def authenticate(self, data: Any, now: float) -> tuple[Credential, memoryview]:
        """Steps 1-7 for a signed message: its sender's credential and the version-1 message bytes it signed
        (not decoded yet). Raises :class:`Refusal`."""
        return self._authenticate(_input(data, now), now)

    def _authenticate(self, data: bytes, now: float) -> tuple[Credential, memoryview]:
        if not is_signed(data):
            raise Refusal("unsigned", "message is not signed (no signed envelope)")
        env = _open_envelope(data)
        checked = self._credential(env.credential)
        cred = checked.credential
        problem = cred.validity_problem(now)
        if problem is not None:
            raise Refusal(*problem, sender=cred.member, group=cred.group)
        with self._lock:
            rl = self._revocations.get((cred.group, cred.authority_key_id.hex()))
        if rl is not None and cred.id in rl.revoked:
            raise Refusal("revoked", f"credential {cred.id[:16]} of {cred.member!r} is revoked by revocation list "
                                     f"#{rl.sequence} of group {cred.group!r}", cred.member, cred.group)
        if not _verifies(checked.public_key, env.signature, env.signed):
            raise Refusal("bad-signature", f"the signature of the message from {cred.member!r} does not verify against "
                                           f"its credential {cred.id[:16]} (the message was changed in transit, or "
                                           "signed with another key)", cred.member, cred.group)
        return cred, env.message

    def _credential(self, raw: bytes) -> _Checked:
        """Steps 2-4: the credential parsed, from a trusted authority, its signature verified (cached)."""
        with self._lock:
            hit = self._checked.get(raw)
            if hit is not None:
                return hit
            authorities = dict(self._authorities)
        cred = read_credential(raw)
        keys = authorities.get(cred.group)
        if not keys:
            raise Refusal("non-member", f"credential of {cred.member!r} is for group {cred.group!r}, for which no "
                                        "authority is trusted here", cred.member, cred.group)
        authority = keys.get(cred.authority_key_id)
        if authority is None:
            raise Refusal("non-member", f"credential of {cred.member!r} for group {cred.group!r} was issued by authority "
                                        f"{cred.authority_key_id.hex()}, not by the group's "
                                        f"({', '.join(sorted(k.hex() for k in keys))})", cred.member, cred.group)
        if not _verifies(authority, cred.signature, cred.signed_bytes):
            raise Refusal("bad-credential", f"credential {cred.id[:16]} of {cred.member!r} does not carry a valid "
                                            f"signature of authority {cred.authority_key_id.hex()}", cred.member, cred.group)
        try:
            key = ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), cred.public_key)
        except ValueError:
            raise Refusal("bad-credential", f"credential {cred.id[:16]} of {cred.member!r}: its public key is not a "
                                            "point of P-256", cred.member, cred.group) from None
        checked = _Checked(cred, key)
        with self._lock:
            if self._authorities.get(cred.group, {}).get(cred.authority_key_id) is authority:  # still trusted
                while len(self._checked) >= self.credential_capacity:
                    del self._checked[next(iter(self._checked))]  # the oldest
                self._checked[raw] = checked
        return checked

    def _fresh(self, msg: Message, cred: Credential | None, now: float, pending: Container[tuple]) -> Verified:
        """Steps 10-11: freshness and replay."""
        key = (msg.group, msg.sender, msg.timestamp)
        if self.window_s is not None:
            ts, lo = msg.timestamp, now - self.window_s - self.skew_s
            with self._lock:
                horizon = self._horizon
            if ts < lo or ts < horizon:
                edge = f"the window's lower edge {lo:.3f}" if ts < lo else f"the replay cache's horizon {horizon:.3f}"
                raise Refusal("stale", f"message from {msg.sender!r} at {ts:.3f} is {now - ts:.3f} s old: older than "
                                       f"{edge} (window {self.window_s:g} s, skew {self.skew_s:g} s)", msg.sender, msg.group)
            if ts > now + self.skew_s:
                raise Refusal("future", f"message from {msg.sender!r} at {ts:.3f} is {ts - now:.3f} s ahead of this "
                                        f"receiver's clock (skew allowed {self.skew_s:g} s)", msg.sender, msg.group)
            with self._lock:
                seen = key in self._seen
            if seen or key in pending:
                raise Refusal("replayed", f"message from {msg.sender!r} in group {msg.group!r} at {ts!r} was "
                                          "received before", msg.sender, msg.group)
        return Verified(msg, cred, key)

    def admit(self, verified: Sequence[Verified], now: float) -> None:
        """Remember accepted messages in the replay cache, all or none: raises :class:`Refusal` ``replayed`` for
        the first one already remembered (another thread took it first). A no-op without freshness checks."""
        if self.window_s is None or not verified:
            return
        with self._lock:
            self._prune(now - self.window_s - self.skew_s)
            keys = set()
            for v in verified:
                if v.key in self._seen or v.key in keys:
                    m = v.message
                    raise Refusal("replayed", f"message from {m.sender!r} in group {m.group!r} at {m.timestamp!r} "
                                              "was received before", m.sender, m.group)
                keys.add(v.key)
            for k in keys:
                self._seen[k] = None
                heapq.heappush(self._heap, (k[2], k))
            while len(self._seen) > self.replay_capacity:  # full: forget the oldest, and refuse anything as old
                oldest = self._heap[0][0]
                self._prune(math.nextafter(oldest, math.inf))

    def _prune(self, cutoff: float) -> None:
        """Forget every message older than ``cutoff``; never accept one that old again."""
        if cutoff <= self._horizon:
            return
        self._horizon = cutoff
        while self._heap and self._heap[0][0] < cutoff:
            _, k = heapq.heappop(self._heap)
            self._seen.pop(k, None)

    def accept(self, data: Any, now: float) -> Verified:
        """:meth:`verify` and :meth:`admit` one message."""
        v = self.verify(data, now)
        self.admit([v], now)
        return v


def _input(data: Any, now: Any) -> bytes:
    """A received message as immutable bytes (the bytes checked are the bytes decoded), once ``now`` is checked."""
    if isinstance(now, bool) or not isinstance(now, numbers.Real) or not math.isfinite(now):
        raise TrustError(f"now must be a finite number of seconds, got {show(now)}")
    if isinstance(data, bytes):
        return data
    try:
        return bytes(memoryview(data))
    except (TypeError, ValueError):
        raise Refusal("malformed", f"a message must be bytes, got {type(data).__name__}") from None


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return f"{value[0]!r} v{value[1]!r}"
    return repr(value)
