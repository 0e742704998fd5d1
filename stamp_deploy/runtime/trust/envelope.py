"""Signed envelopes (no torch): a member's signature and credential around the version-1 message it broadcasts.

A member (:class:`Identity`) signs every message it broadcasts; the signature
and its credential travel with the message in a *signed envelope* around the
version-1 message of :mod:`stamp_deploy.runtime.message`. The byte format
(version 1) is specified in docs/formats/wire-message.md (section Signed
envelope); its first 4 bytes tell it from an unsigned message
(:func:`is_signed`), and opening one checks its sizes before anything is hashed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives import serialization

from .credentials import _MIN_CREDENTIAL, read_credential
from .errors import Refusal, TrustError
from .keys import SIGNATURE_BYTES, _sign, load_private_key

ENVELOPE_MAGIC = b"STSG"
ENVELOPE_VERSION = 1
_ENVELOPE_PREFIX = 7  # magic, version, credential length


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
        own = self.private_key.public_key().public_bytes(
            serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint
        )
        if own != self.credential.public_key:
            raise TrustError(
                f"credential {self.credential.id[:16]} of {self.credential.member!r} is for another key "
                "than this private key"
            )
        self._prefix = (
            ENVELOPE_MAGIC
            + bytes([ENVELOPE_VERSION])
            + len(self.credential.raw).to_bytes(2, "little")
            + self.credential.raw
        )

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


def credential_bytes(data: bytes) -> bytes | None:
    """The credential a signed envelope carries, read without any check (None when ``data`` is no envelope): what a
    receiver groups a frame's messages by before it spends anything on them. Nothing it says is trusted."""
    if not is_signed(data) or len(data) < _ENVELOPE_PREFIX:
        return None
    return bytes(data[_ENVELOPE_PREFIX : _ENVELOPE_PREFIX + int.from_bytes(data[5:7], "little")])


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
        raise Refusal(
            "malformed", f"credential length {n} leaves no room for a message and its signature in {total} bytes"
        )
    return _Envelope(
        bytes(view[_ENVELOPE_PREFIX:end]),
        view[end : total - SIGNATURE_BYTES],
        view[: total - SIGNATURE_BYTES],
        bytes(view[total - SIGNATURE_BYTES :]),
    )
