"""The receiver's trust (no torch): :class:`GroupTrust` checks every received message before it is used.

A receiver (:class:`GroupTrust`) checks the credential against the group's
authority key, the signature against the credential, the message's group,
protocol and sender against the credential, its freshness and that it was not
seen before, and refuses anything else with a
:class:`~stamp_deploy.runtime.trust.errors.Refusal` whose ``reason`` says why.
The checks, their order (steps 1 to 11), the caches and their bounds are
specified in docs/formats/wire-message.md (section Verifying).

The steps are public, so that a receiver can run cheap checks before
expensive ones: :meth:`GroupTrust.open` (steps 1-6; it neither hashes nor
decodes the message), :meth:`GroupTrust.check_signature` (7),
:meth:`Opened.decode` (8), :meth:`GroupTrust.check_claims` (9) and
:meth:`GroupTrust.fresh` (10-11). :meth:`GroupTrust.verify` is exactly their
composition in that order; a receiver that orders them otherwise must still
run every one before it uses a message.
"""

from __future__ import annotations

import heapq
import math
import numbers
import threading
from dataclasses import dataclass, field
from typing import Any, Container, Sequence

from cryptography.hazmat.primitives.asymmetric import ec

from ..message import Message, MessageError, decode
from ..wire import show
from .credentials import Credential, read_credential
from .envelope import _open_envelope, is_signed
from .errors import Refusal, TrustError
from .keys import _verifies, authority_key_id, load_public_key
from .revocation import RevocationList, read_revocations

FRESHNESS_WINDOW_S = 0.2  # how old a message may be, by default
CLOCK_SKEW_S = 0.05  # the clock skew allowed both ways, by default


@dataclass(frozen=True, eq=False)
class Verified:
    """A message that passed :meth:`GroupTrust.verify`: the message, its sender's credential (None: unsigned)."""

    message: Message
    credential: Credential | None
    key: tuple[str, str, float]  # (group, sender, timestamp): what the replay cache remembers

    @property
    def signed(self) -> bool:
        return self.credential is not None


@dataclass(frozen=True, eq=False)
class Opened:
    """A message :meth:`GroupTrust.open` let through: its sender's credential (None: unsigned, with
    ``accept_unsigned``) and the version-1 message bytes, not decoded, its signature not yet verified.

    ``public_key``, ``signature`` and ``signed_bytes`` are what :meth:`GroupTrust.check_signature` verifies: the
    credential's key, the envelope's signature and the bytes it signs (None for an unsigned message)."""

    credential: Credential | None
    message: bytes | memoryview
    public_key: ec.EllipticCurvePublicKey | None = field(default=None, repr=False)
    signature: bytes | None = field(default=None, repr=False)
    signed_bytes: memoryview | None = field(default=None, repr=False)

    @property
    def signed(self) -> bool:
        return self.credential is not None

    def decode(self) -> Message:
        """Step 8: the version-1 message decoded; raises :class:`Refusal` ``malformed``."""
        try:
            return decode(self.message)
        except MessageError as exc:
            cred = self.credential
            if cred is None:
                raise Refusal("malformed", f"malformed message: {exc}") from None
            raise Refusal(
                "malformed", f"malformed message from {cred.member!r}: {exc}", cred.member, cred.group
            ) from None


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

    def __init__(
        self,
        window_s: float | None = FRESHNESS_WINDOW_S,
        skew_s: float = CLOCK_SKEW_S,
        accept_unsigned: bool = False,
        replay_capacity: int = 65536,
        credential_capacity: int = 4096,
    ):
        for name, v in (("window_s", window_s), ("skew_s", skew_s)):
            if v is not None and (
                isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0
            ):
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
                raise TrustError(
                    f"revocation list of group {rl.group!r} is signed by authority {rl.authority}, which "
                    f"this receiver does not trust for that group (Engine.trust_group)"
                )
            held = self._revocations.get((rl.group, rl.authority))
            if held is not None and (rl.sequence < held.sequence or (rl.sequence == held.sequence and rl != held)):
                raise TrustError(
                    f"revocation list #{rl.sequence} of group {rl.group!r} is not newer than the one held "
                    f"(#{held.sequence}); refusing to roll back"
                )
            self._revocations[(rl.group, rl.authority)] = rl
            return rl

    def revocations(self, group: str) -> list[RevocationList]:
        with self._lock:
            return [rl for (g, _), rl in self._revocations.items() if g == group]

    # -- verification --------------------------------------------------------------------
    def verify(self, data: Any, now: float, pending: Container[tuple] = ()) -> Verified:
        """Check one received message at time ``now`` (seconds since the epoch, the receiver's clock) in the
        order of docs/formats/wire-message.md (section Verifying); ``pending``: replay keys accepted earlier in
        the same frame. Raises :class:`Refusal`; remembers nothing (:meth:`admit` does).

        Exactly :meth:`open`, :meth:`check_signature`, :meth:`Opened.decode`, :meth:`check_claims` and
        :meth:`fresh`, in that order; a receiver may call them itself to run cheap checks first."""
        opened = self.open(data, now)
        self.check_signature(opened)
        msg = opened.decode()
        self.check_claims(msg, opened.credential)
        return self.fresh(msg, opened.credential, now, pending)

    def open(self, data: Any, now: float) -> Opened:
        """Steps 1-6: the envelope parsed, its credential from a trusted authority, valid at ``now`` and not
        revoked (an unsigned message: let through with ``accept_unsigned``, else refused). The message's signature is not verified (:meth:`check_signature`)
        and its bytes are neither hashed nor decoded. Raises :class:`Refusal`."""
        data = _input(data, now)
        if not is_signed(data):
            if not self.accept_unsigned:
                raise Refusal(
                    "unsigned",
                    "message is not signed (no signed envelope: a version-1 message, or not a "
                    "stamp message); only signed messages are accepted (accept_unsigned=False)",
                )
            return Opened(None, data)
        return self._open_signed(data, now)

    def check_signature(self, opened: Opened) -> None:
        """Step 7: the message's signature by its credential's key (a no-op for an unsigned message). Raises
        :class:`Refusal` ``bad-signature``."""
        cred = opened.credential
        if cred is None:
            return
        if not _verifies(opened.public_key, opened.signature, opened.signed_bytes):
            raise Refusal(
                "bad-signature",
                f"the signature of the message from {cred.member!r} does not verify against "
                f"its credential {cred.id[:16]} (the message was changed in transit, or "
                "signed with another key)",
                cred.member,
                cred.group,
            )

    def check_claims(self, msg: Message, credential: Credential | None) -> None:
        """Step 9: the message's group, protocol and sender are its credential's (a no-op for an unsigned
        message). Raises :class:`Refusal` ``wrong-group``, ``wrong-protocol`` or ``sender-mismatch``."""
        cred = credential
        if cred is None:
            return
        for reason, what, got, want in (
            ("wrong-group", "group", msg.group, cred.group),
            (
                "wrong-protocol",
                "protocol",
                (msg.protocol_id, msg.protocol_version),
                (cred.protocol_id, cred.protocol_version),
            ),
            ("sender-mismatch", "sender", msg.sender, cred.member),
        ):
            if got != want:
                raise Refusal(
                    reason,
                    f"message from {msg.sender!r} claims {what} {_show(got)}, its credential "
                    f"{cred.id[:16]} is for {_show(want)}",
                    msg.sender,
                    msg.group,
                )

    def authenticate(self, data: Any, now: float) -> tuple[Credential, memoryview]:
        """Steps 1-7 for a signed message: its sender's credential and the version-1 message bytes it signed
        (not decoded yet). Raises :class:`Refusal`."""
        data = _input(data, now)
        if not is_signed(data):
            raise Refusal("unsigned", "message is not signed (no signed envelope)")
        opened = self._open_signed(data, now)
        self.check_signature(opened)
        return opened.credential, opened.message

    def _open_signed(self, data: bytes, now: float) -> Opened:
        env = _open_envelope(data)
        checked = self._credential(env.credential)
        cred = checked.credential
        problem = cred.validity_problem(now)
        if problem is not None:
            raise Refusal(*problem, sender=cred.member, group=cred.group)
        with self._lock:
            rl = self._revocations.get((cred.group, cred.authority_key_id.hex()))
        if rl is not None and cred.id in rl.revoked:
            raise Refusal(
                "revoked",
                f"credential {cred.id[:16]} of {cred.member!r} is revoked by revocation list "
                f"#{rl.sequence} of group {cred.group!r}",
                cred.member,
                cred.group,
            )
        return Opened(cred, env.message, checked.public_key, env.signature, env.signed)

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
            raise Refusal(
                "non-member",
                f"credential of {cred.member!r} is for group {cred.group!r}, for which no authority is trusted here",
                cred.member,
                cred.group,
            )
        authority = keys.get(cred.authority_key_id)
        if authority is None:
            raise Refusal(
                "non-member",
                f"credential of {cred.member!r} for group {cred.group!r} was issued by authority "
                f"{cred.authority_key_id.hex()}, not by the group's "
                f"({', '.join(sorted(k.hex() for k in keys))})",
                cred.member,
                cred.group,
            )
        if not _verifies(authority, cred.signature, cred.signed_bytes):
            raise Refusal(
                "bad-credential",
                f"credential {cred.id[:16]} of {cred.member!r} does not carry a valid "
                f"signature of authority {cred.authority_key_id.hex()}",
                cred.member,
                cred.group,
            )
        try:
            key = ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), cred.public_key)
        except ValueError:
            raise Refusal(
                "bad-credential",
                f"credential {cred.id[:16]} of {cred.member!r}: its public key is not a point of P-256",
                cred.member,
                cred.group,
            ) from None
        checked = _Checked(cred, key)
        with self._lock:
            if self._authorities.get(cred.group, {}).get(cred.authority_key_id) is authority:  # still trusted
                while len(self._checked) >= self.credential_capacity:
                    del self._checked[next(iter(self._checked))]  # the oldest
                self._checked[raw] = checked
        return checked

    def fresh(
        self, msg: Message, credential: Credential | None, now: float, pending: Container[tuple] = ()
    ) -> Verified:
        """Steps 10-11: ``msg`` is fresh at ``now`` and neither remembered (:meth:`admit`) nor in ``pending``;
        returns it as :class:`Verified` with ``credential``. Raises :class:`Refusal` ``stale``, ``future`` or
        ``replayed``; a no-op check without freshness (``window_s=None``)."""
        key = (msg.group, msg.sender, msg.timestamp)
        if self.window_s is not None:
            ts, lo = msg.timestamp, now - self.window_s - self.skew_s
            with self._lock:
                horizon = self._horizon
            if ts < lo or ts < horizon:
                edge = f"the window's lower edge {lo:.3f}" if ts < lo else f"the replay cache's horizon {horizon:.3f}"
                raise Refusal(
                    "stale",
                    f"message from {msg.sender!r} at {ts:.3f} is {now - ts:.3f} s old: older than "
                    f"{edge} (window {self.window_s:g} s, skew {self.skew_s:g} s)",
                    msg.sender,
                    msg.group,
                )
            if ts > now + self.skew_s:
                raise Refusal(
                    "future",
                    f"message from {msg.sender!r} at {ts:.3f} is {ts - now:.3f} s ahead of this "
                    f"receiver's clock (skew allowed {self.skew_s:g} s)",
                    msg.sender,
                    msg.group,
                )
            with self._lock:
                seen = key in self._seen
            if seen or key in pending:
                raise Refusal(
                    "replayed",
                    f"message from {msg.sender!r} in group {msg.group!r} at {ts!r} was received before",
                    msg.sender,
                    msg.group,
                )
        return Verified(msg, credential, key)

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
                    raise Refusal(
                        "replayed",
                        f"message from {m.sender!r} in group {m.group!r} at {m.timestamp!r} was received before",
                        m.sender,
                        m.group,
                    )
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
