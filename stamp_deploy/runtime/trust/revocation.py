"""Revocation lists (no torch): a group's authority's signed list of the credentials it revoked.

A revocation list is a JSON file (version 1), signed by the authority over the
canonical bytes of its body and sequenced, so that a receiver replaces the list
it holds only by a newer one. The format is specified in
docs/formats/wire-message.md (section Revocation list). :func:`revoke` adds a
credential to a list and writes it atomically; :func:`read_revocations` reads
one strictly and verifies its signature, refusing anything else with
:class:`~stamp_deploy.runtime.trust.errors.TrustError`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from ...atomic import write_text
from ..message import MessageError
from ..wire import show, strict_json
from .credentials import _ms, read_credential
from .errors import Refusal, TrustError
from .keys import (
    KEY_ID_BYTES,
    SIGNATURE_BYTES,
    _sign,
    _verifies,
    authority_key_id,
    load_private_key,
    load_public_key,
)

REVOCATIONS_FORMAT = "stamp-revocations"
REVOCATIONS_VERSION = 1
MAX_REVOCATIONS_BYTES = 16 * 1024 * 1024
_MAX_SAFE = 2**53 - 1
_BODY_KEYS = ("format", "version", "group", "authority", "sequence", "issued_ms", "revoked")


@dataclass(frozen=True)
class RevocationList:
    """A verified revocation list of one group's authority."""

    group: str
    authority: str  # key id, hex
    sequence: int
    issued_ms: int
    revoked: frozenset[str]

    def body(self) -> dict:
        return {
            "format": REVOCATIONS_FORMAT,
            "version": REVOCATIONS_VERSION,
            "group": self.group,
            "authority": self.authority,
            "sequence": self.sequence,
            "issued_ms": self.issued_ms,
            "revoked": sorted(self.revoked),
        }


def _canonical(body: dict) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def sign_revocations(
    authority_private_key: Any, group: str, sequence: int, revoked: Iterable[str], issued: float
) -> str:
    """A revocation list's file text (in the format of docs/formats/wire-message.md), signed by the authority."""
    key = load_private_key(authority_private_key)
    rl = RevocationList(
        group, authority_key_id(key.public_key()).hex(), sequence, _ms("issued", issued), frozenset(revoked)
    )
    body = _check_body(rl.body(), "revocation list")
    return (
        json.dumps({"body": body, "signature": _sign(key, _canonical(body)).hex()}, indent=2, ensure_ascii=False) + "\n"
    )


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
        raise TrustError(
            f"{where}: signed by authority {body['authority']} of group {body['group']!r}, not by a "
            f"trusted authority of that group ({', '.join(sorted(keys)) or 'none trusted'})"
        )
    if not _verifies(keys[body["authority"]], bytes.fromhex(sig), _canonical(body)):
        raise TrustError(
            f"{where}: the signature does not verify against authority {body['authority']} "
            f"(the list was changed, or signed by another key)"
        )
    return RevocationList(
        body["group"], body["authority"], body["sequence"], body["issued_ms"], frozenset(body["revoked"])
    )


def _is_hex(text: str) -> bool:
    return all(c in "0123456789abcdef" for c in text)


def _check_body(body: Any, where: str) -> dict:
    if not isinstance(body, dict) or set(body) != set(_BODY_KEYS):
        got = sorted(body) if isinstance(body, dict) else type(body).__name__
        raise TrustError(
            f"{where}: body must be an object with exactly the keys {', '.join(_BODY_KEYS)}, got {show(got)}"
        )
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


def revoke(
    list_path: str | Path, authority_private_key: Any, credential: bytes, now: float
) -> tuple[RevocationList, bool]:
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
        raise TrustError(
            f"credential {cred.id[:16]} of {cred.member!r} was issued by authority {cred.authority_key_id.hex()}, "
            f"not by this key ({own.hex()})"
        )
    path = Path(list_path)
    if path.exists():
        old = read_revocations(path, [key.public_key()])
        if old.group != cred.group:
            raise TrustError(
                f"{path}: a revocation list of group {old.group!r}, the credential is of group {cred.group!r}"
            )
        if cred.id in old.revoked:
            return old, False
        sequence, revoked = old.sequence + 1, old.revoked | {cred.id}
    else:
        sequence, revoked = 1, frozenset({cred.id})
    write_text(path, sign_revocations(key, cred.group, sequence, revoked, now))
    return read_revocations(path, [key.public_key()]), True
