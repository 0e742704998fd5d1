"""P-256 keys, authority key ids and ECDSA signatures (no torch; every primitive from ``cryptography``).

A signature is 64 bytes ``r || s`` with low S, so a signed byte string has
exactly one valid signature; an authority key id is IEEE 1609.2's HashedId8 of
the key. Both are specified in docs/formats/wire-message.md (section
Authenticated messages).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, utils

from .errors import TrustError

KEY_ID_BYTES = 8
SIGNATURE_BYTES = 64
POINT_BYTES = 33  # a SEC1 compressed P-256 point
_N = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551  # the order of P-256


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
        raise TrustError(
            f"{_where(source, 'public key')}: not a P-256 (secp256r1) key; make one with "
            "`stamp group authority` or `stamp keys generate`"
        )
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
        raise TrustError(
            f"{_where(source, 'private key')}: not a P-256 (secp256r1) key; make one with "
            "`stamp group authority` or `stamp keys generate`"
        )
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
