"""Group credentials (no torch): what a group's authority issues each admitted member, and how they are read.

A *credential* is the member's public key, group, protocol id and version, the
model it runs and a validity period, signed by the group's authority; its id
(:func:`credential_id`) is what a revocation list names. The byte format
(version 2) is specified in docs/formats/wire-message.md (section Credential);
:func:`issue_credential` writes it and :func:`read_credential` reads it
strictly, refusing anything else with :class:`~stamp_deploy.runtime.trust.errors.Refusal`
``bad-credential``. The authority's signature is checked by the receiver
(:mod:`~stamp_deploy.runtime.trust.verifier`), against the key it trusts.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass, field
from typing import Any

from cryptography.hazmat.primitives import serialization

from ..wire import show
from .errors import Refusal, TrustError
from .keys import (
    KEY_ID_BYTES,
    POINT_BYTES,
    SIGNATURE_BYTES,
    _sha256,
    _sign,
    authority_key_id,
    load_private_key,
    load_public_key,
)

CREDENTIAL_MAGIC = b"STCR"
CREDENTIAL_VERSION = 2  # 2: the credential names the member's model (1 did not)
_TIME = 8  # bytes of not_before / not_after
_MIN_CREDENTIAL = 4 + 1 + 5 * 2 + POINT_BYTES + 2 * _TIME + KEY_ID_BYTES + SIGNATURE_BYTES  # five 1-byte strings
_STRINGS = ("member", "group", "protocol_id", "protocol_version", "model")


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
            return "not-yet-valid", (
                f"credential {self.id[:16]} of {self.member!r} is valid from "
                f"{_iso(self.not_before_ms)}, after now ({_iso(t)})"
            )
        if t > self.not_after_ms:
            return (
                "expired",
                f"credential {self.id[:16]} of {self.member!r} expired at {_iso(self.not_after_ms)} (now {_iso(t)})",
            )
        return None


def issue_credential(
    authority_private_key: Any,
    member_public_key: Any,
    member: str,
    group: str,
    protocol_id: str,
    protocol_version: str,
    not_before: float,
    not_after: float,
    *,
    model: str,
) -> bytes:
    """A credential (bytes, in the format of docs/formats/wire-message.md) for ``member``'s key, signed by the group's authority.

    The keys are key objects, PEM bytes or PEM file paths; ``not_before`` and
    ``not_after`` are seconds since the Unix epoch (stored as milliseconds); ``model`` is the model the member
    runs (its pack's agent ref)."""
    authority = load_private_key(authority_private_key)
    point = load_public_key(member_public_key).public_bytes(
        serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint
    )
    parts = [CREDENTIAL_MAGIC, bytes([CREDENTIAL_VERSION])]
    for name, value in zip(_STRINGS, (member, group, protocol_id, protocol_version, model)):
        parts.append(_string_field(name, value))
    start, end = _ms("not_before", not_before), _ms("not_after", not_after)
    if end <= start:
        raise TrustError(f"not_after ({_iso(end)}) must be after not_before ({_iso(start)})")
    parts += [
        point,
        start.to_bytes(_TIME, "little", signed=True),
        end.to_bytes(_TIME, "little", signed=True),
        authority_key_id(authority.public_key()),
    ]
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
    if not value.isprintable():
        raise TrustError(f"credential {name} has a character that is not printable: {show(value)}")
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
        _bad(
            f"unknown credential version {raw[4]} (this reader knows {CREDENTIAL_VERSION}"
            f"{'; a version-1 credential names no model: issue it again' if raw[4] == 1 else ''})"
        )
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
        if not strings[-1].isprintable():  # a member id is shown in refusal texts and logs
            _bad(f"credential {name} has a character that is not printable: {show(strings[-1])}")
        pos += 1 + n
    rest = len(raw) - pos
    want = POINT_BYTES + 2 * _TIME + KEY_ID_BYTES + SIGNATURE_BYTES
    if rest != want:
        _bad(
            f"credential has {rest} bytes after its strings, expected exactly {want} "
            f"(key, validity, authority key id, signature)"
        )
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
    return Credential(
        member,
        group,
        protocol_id,
        protocol_version,
        model,
        point,
        start,
        end,
        key_id,
        signature,
        _sha256(raw[:-SIGNATURE_BYTES]).hex(),
        raw,
    )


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
