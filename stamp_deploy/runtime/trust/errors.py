"""The trust layer's two errors: :class:`TrustError` for what cannot be used, :class:`Refusal` for a message refused.

A :class:`Refusal`'s ``reason`` is one code of :data:`REASONS`; the receiver's
checks (:class:`~stamp_deploy.runtime.trust.verifier.GroupTrust`) raise the first
that applies.
"""

from __future__ import annotations

from ..message import MessageError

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
