"""Pack signatures with OpenSSF model signing (``model-signing``) and a local
elliptic-curve key: works offline, no certificate authority, no transparency log.

The signature (``pack.sig``, a Sigstore bundle) covers every file of the pack,
``manifest.json`` included, so a manifest or model edited after signing is
refused by :func:`signature_problems`.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..atomic import write_bytes
from .manifest import SIGNATURE, PackError

__all__ = ["generate_keys", "sign_pack", "signature_problems"]


def generate_keys(out_dir: str | Path, name: str = "stamp-signing") -> tuple[Path, Path]:
    """Write a P-256 key pair: ``NAME.pem`` (private, mode 0600) and ``NAME.pub``."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    out = Path(out_dir)
    priv, pub = out / f"{name}.pem", out / f"{name}.pub"
    for p in (priv, pub):
        if p.exists():
            raise FileExistsError(f"{p}: exists; refusing to overwrite a key")
    key = ec.generate_private_key(ec.SECP256R1())
    out.mkdir(parents=True, exist_ok=True)
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(priv, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    write_bytes(
        pub, key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    return priv, pub


def _hashing():
    from model_signing import hashing

    return hashing.Config().set_ignored_paths(paths=[SIGNATURE], ignore_git_paths=False)


def sign_pack(pack_dir: str | Path, private_key: str | Path) -> Path:
    """Sign every file of the pack into ``pack.sig``."""
    from model_signing import signing

    pack_dir, private_key = Path(pack_dir), Path(private_key)
    if not private_key.is_file():
        raise FileNotFoundError(f"{private_key}: no such signing key (make one with `stamp keys generate`)")
    sig = pack_dir / SIGNATURE
    try:
        signing.Config().use_elliptic_key_signer(private_key=private_key).set_hashing_config(_hashing()).sign(
            pack_dir, sig
        )
    except ValueError as exc:
        raise PackError(f"{private_key}: cannot sign with this key ({exc})") from None
    return sig


def signature_problems(pack_dir: str | Path, public_key: str | Path) -> list[str]:
    """Empty when ``pack.sig`` is a valid signature of exactly these files by ``public_key``."""
    from model_signing import verifying

    pack_dir, public_key = Path(pack_dir), Path(public_key)
    if not public_key.is_file():
        return [f"{public_key}: no such public key"]
    sig = pack_dir / SIGNATURE
    if not sig.is_file():
        return [f"{SIGNATURE}: missing; the pack is not signed but a trusted key was given"]
    try:
        verifying.Config().use_elliptic_key_verifier(public_key=public_key).set_hashing_config(_hashing()).verify(
            pack_dir, sig
        )
    except Exception as exc:  # model_signing raises ValueError and library-specific errors alike
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [f"{SIGNATURE}: signature check failed against {public_key.name}: {first[:300]}"]
    return []
