"""Authenticated wire messages (no torch): group credentials, signed envelopes, revocation lists, the receiver's trust.

In the manner of IEEE 1609.2 and ETSI TS 103 097 (ECDSA over NIST P-256 with
SHA-256, every primitive from the ``cryptography`` package): each collaboration
group has an *authority* key pair; the authority issues every admitted member a
*credential* and may revoke it in a signed *revocation list*. A member signs
every message it broadcasts, in a *signed envelope* around the version-1
message of :mod:`stamp_deploy.runtime.message`; a receiver
(:class:`GroupTrust`) checks it and refuses anything else with a
:class:`Refusal` whose ``reason`` says why. The formats and the receiver's
checks are specified in docs/formats/wire-message.md (section Authenticated
messages), their normative text.

One module per noun: :mod:`.keys` (keys, key ids, signatures),
:mod:`.credentials`, :mod:`.envelope` (and the signing :class:`Identity`),
:mod:`.revocation`, :mod:`.verifier` (:class:`GroupTrust`), :mod:`.errors`.
This package re-exports their public names.
"""

from .credentials import (
    CREDENTIAL_MAGIC,
    CREDENTIAL_VERSION,
    Credential,
    credential_id,
    issue_credential,
    read_credential,
)
from .envelope import (
    ENVELOPE_MAGIC,
    ENVELOPE_VERSION,
    Identity,
    envelope_overhead,
    is_signed,
)
from .errors import REASONS, Refusal, TrustError
from .keys import (
    KEY_ID_BYTES,
    POINT_BYTES,
    SIGNATURE_BYTES,
    authority_key_id,
    load_private_key,
    load_public_key,
)
from .revocation import (
    MAX_REVOCATIONS_BYTES,
    REVOCATIONS_FORMAT,
    REVOCATIONS_VERSION,
    RevocationList,
    read_revocations,
    revoke,
    sign_revocations,
)
from .verifier import (
    CLOCK_SKEW_S,
    FRESHNESS_WINDOW_S,
    GroupTrust,
    Opened,
    Verified,
    is_fresh,
)

__all__ = [
    "CREDENTIAL_MAGIC",
    "CREDENTIAL_VERSION",
    "ENVELOPE_MAGIC",
    "ENVELOPE_VERSION",
    "REVOCATIONS_FORMAT",
    "REVOCATIONS_VERSION",
    "MAX_REVOCATIONS_BYTES",
    "KEY_ID_BYTES",
    "SIGNATURE_BYTES",
    "POINT_BYTES",
    "REASONS",
    "FRESHNESS_WINDOW_S",
    "CLOCK_SKEW_S",
    "is_fresh",
    "TrustError",
    "Refusal",
    "Credential",
    "Identity",
    "RevocationList",
    "Opened",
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
