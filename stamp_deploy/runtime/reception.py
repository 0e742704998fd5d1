"""One frame received: every message judged on its own, cheapest check first, and the work of a frame bounded.

:meth:`Engine.receive <stamp_deploy.runtime.engine.Engine.receive>` is the one call a vehicle makes per frame;
this module is its body. A message of the frame passes, in this order (a refused one goes no further, and its
:class:`Verdict` says why with a code of :data:`REASONS`):

1. **Count.** At most :attr:`Limits.max_messages` messages of a frame are looked at, taken in turn from each
   credential they carry (so that one sender cannot crowd the others out); the rest are refused ``over-capacity``
   unread, so what a frame costs does not grow with what arrives.
2. **Size.** A message longer than any valid message of the packs held (their protocol shapes, the densest codec,
   the largest header and envelope) is refused ``too-large`` before a byte of it is hashed or parsed.
3. **Credential** (:meth:`GroupTrust.open`): the envelope, its credential's authority, validity and revocation; the
   message's own signature is not checked yet.
4. **Header** (:func:`~stamp_deploy.runtime.message.read_header`): parsed, the payload not decoded; its claims
   against the credential, a pack of its group, protocol and shape held (``no-pack``, ``wrong-protocol``,
   ``wrong-shape``), its pose within :class:`Limits` of the world and of the ego (``out-of-range``: a pose that far
   cannot share the ego's view, and a warp of it would overflow), its timestamp fresh and new (``stale``,
   ``future``, ``replayed``).
5. **One message per sender.** Of a sender's messages in a group the newest whose signature verifies is kept;
   older ones are refused ``superseded`` and copies of the kept one ``replayed``, unverified.
6. **Signature and payload**: the signature verified, then the payload decoded (its shape is already known).
7. **Senders per frame.** At most :attr:`Limits.max_senders` senders are kept, in the order of their newest
   messages; the others' messages are refused ``over-capacity`` before their signatures are checked.
8. **Guard**: the pack's guard (:mod:`.guard`) judges the group's messages together (``guard:<test>``); a pack
   exported without a guard profile, or an ``Engine(guard=False)``, says so in each verdict's text.
9. **Time and pose** (:mod:`.motion`, :mod:`.alignment`): with the engine's ``compensate_motion``, a message whose
   sender's previous message the engine remembers is brought forward from its capture time to the ego's frame
   time ``at`` (its moving objects carried by the motion between the two); with ``correct_poses`` and the ego's
   own view, its sender pose is corrected by registering it against that view, within :class:`~.alignment.Bounds`
   (a correction beyond them is not applied, and the verdict says so). The warp of step 10 goes from the
   (corrected) sender pose at capture to the ego's pose at its frame time, so both vehicles' motion between the
   two instants is compensated exactly when the poses are right.
10. **Revert and warp**: one ``reverter_warp`` call per group; a message whose local feature is not finite or beyond
    :data:`MAX_FEATURE_ABS` is refused ``bad-feature``.
11. **Replay cache and history**: only then are the accepted messages remembered (for replays, and as their
    senders' previous messages for step 9); a refused message never is, so a retry of a good message that came
    with bad ones is not a replay.

A bad message never raises; a bad call (the ego's pose, the clock, the ego's own map) raises
:class:`~stamp_deploy.runtime.engine.EngineError`. The accepted messages of a frame give the same features whatever
else came with them, since everything refused is refused before the reverter runs (except ``bad-feature``, which
is judged row by row).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .alignment import Correction, corrector
from .guard import Judgement, message_theta
from .message import Header, MessageError, read_header
from .motion import compensate, earlier
from .trust import REASONS as TRUST_REASONS
from .trust import Refusal, Verified
from .trust.envelope import credential_bytes

if TYPE_CHECKING:
    from .engine import Engine, LoadedPack

__all__ = ["Limits", "Verdict", "Reception", "REASONS", "MAX_FEATURE_ABS", "receive_frame"]

MAX_FEATURE_ABS = 65504.0  # the largest float16: what an fp16 pack can compute, and a bound sums over agents keep
_ENVELOPE_ALLOWANCE = 64 * 1024  # signed envelope and credential around a message, at most (generous)
_HEADER_ALLOWANCE = 8 + 64 * 1024  # length prefix and the largest header a reader accepts

REASONS = {
    **TRUST_REASONS,
    "over-capacity": "more messages or senders in the frame than the engine's limits admit",
    "too-large": "longer than any valid message of the packs this vehicle holds",
    "no-pack": "this vehicle holds no pack of the message's group",
    "wrong-shape": "the feature shape is not the one the group's pack receives",
    "out-of-range": "the sender's pose is outside the world, or too far from the ego to share its view",
    "superseded": "a newer message of the same sender in the same group came in this frame",
    "bad-feature": "the reverted local feature is not finite or beyond MAX_FEATURE_ABS",
    "guard:atypical": "the guard: the feature's per-channel levels and spreads are not those of the protocol's features",
    "guard:smoothness": "the guard: the feature's spatial structure is not that of the protocol's features",
    "guard:texture": "the guard: the map is flat where the ego's grid is, unlike the rest of it",
    "guard:registration": "the guard: the map agrees better with the ego's view or a witness when shifted",
    "guard:agreement": "the guard: the map disagrees with what the ego sees where they overlap",
    "guard:witnesses": "the guard: the map disagrees with the best of the other models' messages",
}


@dataclass(frozen=True)
class Limits:
    """The bounds that keep a frame's work bounded whatever arrives, and a pose physical.

    ``max_senders``: the messages a frame keeps, one per sender (no more than the loaded agent pack's fusion layer
    takes besides the ego); 16 is more CAVs than any scene of the field's datasets has (OPV2V: at most 7)."""

    max_messages: int = 64  # messages of a frame looked at; the rest refused unread
    max_senders: int = 16  # messages of a frame kept (one per sender)
    max_range_m: float = 1000.0  # the farthest a sender may be from the ego (x, y), in metres
    max_coordinate_m: float = 1e7  # the largest |x|, |y|, |z| of any pose (world frames, e.g. UTM, stay below)
    max_angle_deg: float = 360.0  # the largest |roll|, |yaw|, |pitch|

    def __post_init__(self):
        for name in ("max_messages", "max_senders"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"Limits.{name} must be a positive integer, got {v!r}")
        for name in ("max_range_m", "max_coordinate_m", "max_angle_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"Limits.{name} must be a finite positive number, got {v!r}")

    def pose_problem(self, pose: Sequence[float]) -> str | None:
        """Why ``pose`` (x, y, z, roll, yaw, pitch) is not a pose of the world, or None."""
        coords, angles = np.abs(np.asarray(pose[:3], float)), np.abs(np.asarray(pose[3:], float))
        if not (coords <= self.max_coordinate_m).all():
            return f"a coordinate beyond {self.max_coordinate_m:g} m"
        if not (angles <= self.max_angle_deg).all():
            return f"an angle beyond {self.max_angle_deg:g} degrees"
        return None


@dataclass(frozen=True)
class Verdict:
    """What the engine decided about one message of a frame.

    ``sender`` and ``group``: what the message claims, when that much could be read; ``reason``: ``"accepted"`` or
    a code of :data:`REASONS`; ``text``: the details; ``guard``: the guard's judgement with its scores (None: the
    guard did not judge it, and ``text`` says why); ``compensated_s``: how far in time its map was brought forward
    (None: it was not); ``correction``: its pose correction (None: not attempted)."""

    index: int
    sender: str | None
    group: str | None
    accepted: bool
    reason: str
    text: str
    guard: Judgement | None = None
    compensated_s: float | None = None
    correction: Correction | None = None


@dataclass(frozen=True, eq=False)
class Reception:
    """One frame received: the accepted messages as local features in the ego's frame, (A, C, H, W) in the order
    given (``accepted``: their indices among the messages), and one :class:`Verdict` per message."""

    features: np.ndarray
    accepted: list[int]
    verdicts: list[Verdict] = field(default_factory=list)

    @property
    def refused(self) -> list[Verdict]:
        return [v for v in self.verdicts if not v.accepted]


@dataclass
class _Candidate:
    """A message on its way through the frame: what has been read of it so far."""

    index: int
    data: bytes
    opened: object = None  # the trust layer's Opened: credential and the signed message's bytes
    header: Header | None = None
    pack: "LoadedPack | None" = None
    verified: Verified | None = None
    aligned: object = None  # the message as step 9 left it (its map brought forward, its pose corrected)

    @property
    def credential(self):
        return self.opened.credential


class _Refused(Exception):
    """A message refused before anything of it was read that could name its sender (its type or its size)."""

    def __init__(self, reason: str, text: str):
        self.reason, self.text = reason, text


def receive_frame(
    engine: "Engine",
    messages: Sequence[bytes],
    ego: np.ndarray,
    now: float,
    own: np.ndarray | None,
    own_protocol: np.ndarray | None,
    at: float | None = None,
) -> Reception:
    """The body of :meth:`Engine.receive`: ``ego``, ``now`` and ``at`` (the ego's frame time; None: ``now``) already
    checked (see the module docstring)."""
    verdicts: list[Verdict | None] = [None] * len(messages)
    limits = engine.limits
    held = {p.group: p for p in engine.packs.values()}  # the packs of this frame: one per group
    max_bytes = max((_max_wire_bytes(p) for p in held.values()), default=None)  # None: no pack, all refused no-pack
    examined, looked = [], _fair_share(messages, limits.max_messages)
    for k, data in enumerate(messages):
        if k not in looked:
            verdicts[k] = _refusal(
                k,
                None,
                "over-capacity",
                f"the engine looks at {limits.max_messages} messages of a "
                "frame at most (Limits.max_messages), shared out among the "
                "credentials they carry",
            )
            continue
        try:
            examined.append(_read(engine, held, k, data, ego, now, max_bytes))
        except (Refusal, _Refused) as r:
            verdicts[k] = _refusal(k, getattr(r, "sender", None), r.reason, r.text, getattr(r, "group", None))
    kept = _one_per_sender(engine, examined, verdicts)
    for c in kept:
        how = f"signed, credential {c.credential.id[:16]}" if c.credential is not None else "unsigned"
        verdicts[c.index] = Verdict(c.index, c.header.sender, c.header.group, True, "accepted", how)
    mines = _OwnViews(engine, own, own_protocol)
    kept = _guarded(engine, kept, verdicts, ego, mines)
    _aligned(engine, kept, verdicts, ego, now if at is None else at, mines)
    features, kept = _reverted(engine, kept, verdicts, ego)
    kept = _remember(engine, kept, verdicts, now)
    return Reception(
        features[[i for i, _ in kept]] if kept else _none(held, features), [c.index for _, c in kept], verdicts
    )


def _fair_share(messages: Sequence, limit: int) -> set[int]:
    """The indices of the at most ``limit`` messages a frame looks at: taken in turn from each credential the
    messages carry (unchecked; messages without one share a turn), in the order given, so that no sender, nor
    anyone copying its credential, crowds the others out of a frame."""
    if len(messages) <= limit:
        return set(range(len(messages)))
    queues: dict[bytes | None, list[int]] = {}
    for k, data in enumerate(messages):
        key = credential_bytes(data) if isinstance(data, (bytes, bytearray, memoryview)) else None
        queues.setdefault(key, []).append(k)
    chosen: list[int] = []
    for turn in itertools.zip_longest(*queues.values()):
        chosen += [k for k in turn if k is not None][: limit - len(chosen)]
        if len(chosen) == limit:
            break
    return set(chosen)


def _refusal(k: int, sender, reason: str, text: str, group=None) -> Verdict:
    return Verdict(k, sender, group, False, reason, text)


def _max_wire_bytes(pack: "LoadedPack") -> int:
    """The longest a valid message of ``pack``'s group can be: the densest codec (sparse fp32 with every cell) of its
    protocol shape, the largest header and the signed envelope."""
    c, h, w = pack.protocol_spec.shape
    return _HEADER_ALLOWANCE + h * w * (4 * c + 4) + _ENVELOPE_ALLOWANCE


def _read(engine: "Engine", held: dict, k: int, data, ego: np.ndarray, now: float, max_bytes: int | None) -> _Candidate:
    """Steps 2 to 4 of the module docstring for message ``k``: what can be checked before its signature."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _Refused("malformed", f"a message must be bytes, got {type(data).__name__}")
    size = memoryview(data).nbytes
    if max_bytes is not None and size > max_bytes:
        raise _Refused("too-large", f"{size} bytes; the longest valid message of the packs held is {max_bytes} bytes")
    c = _Candidate(k, bytes(data))
    trust = engine.group_trust
    c.opened = trust.open(c.data, now)
    cred = c.credential
    try:
        c.header = read_header(c.opened.message)
    except MessageError as exc:
        who = f" from {cred.member!r}" if cred is not None else ""
        raise Refusal(
            "malformed", f"malformed message{who}: {exc}", *((cred.member, cred.group) if cred else ())
        ) from None
    head = c.header
    if cred is not None:
        trust.check_claims(head, cred)
    c.pack = _pack_of(held, head)
    problem = engine.limits.pose_problem(head.pose)
    far = math.hypot(head.pose[0] - ego[0], head.pose[1] - ego[1])
    if problem is None and far > engine.limits.max_range_m:
        problem = f"{far:.4g} m from the ego, beyond the {engine.limits.max_range_m:g} m a sender may be"
    if problem is not None:
        raise Refusal("out-of-range", f"message from {head.sender!r}: its pose has {problem}", head.sender, head.group)
    trust.fresh(head, cred, now)
    return c


def _pack_of(held: dict, head: Header) -> "LoadedPack":
    """The pack of ``held`` (group -> pack) that receives a message of ``head``'s group, protocol and shape;
    :class:`Refusal` if none is held."""
    pack = held.get(head.group)
    who = f"message from {head.sender!r}"
    if pack is None:
        groups = ", ".join(sorted(repr(g) for g in held)) or "none"
        raise Refusal(
            "no-pack",
            f"{who}: this vehicle holds no pack for group {head.group!r} (groups: {groups})",
            head.sender,
            head.group,
        )
    p = pack.manifest.protocol
    if (head.protocol_id, head.protocol_version) != (p.id, p.version):
        raise Refusal(
            "wrong-protocol",
            f"{who}: protocol {head.protocol_id!r} v{head.protocol_version!r}, group "
            f"{head.group!r} speaks {p.id!r} v{p.version!r}",
            head.sender,
            head.group,
        )
    want = (1, *pack.protocol_spec.shape)
    if head.shape != want:
        raise Refusal(
            "wrong-shape",
            f"{who}: feature shape {list(head.shape)}, group {head.group!r} expects {list(want)}",
            head.sender,
            head.group,
        )
    return pack


def _one_per_sender(engine: "Engine", examined: list[_Candidate], verdicts: list) -> list[_Candidate]:
    """Steps 5 to 7: of each sender's messages in a group the newest whose signature verifies and payload decodes,
    for at most ``max_senders`` senders (in the order of their newest messages); every other message refused, and
    only the kept ones' and the forged ones' signatures checked. In the order given."""
    by_sender: dict[tuple[str, str], list[_Candidate]] = {}
    for c in examined:
        by_sender.setdefault((c.header.group, c.header.sender), []).append(c)
    queues = sorted(
        (sorted(cands, key=lambda c: (-c.header.timestamp, c.index)) for cands in by_sender.values()),
        key=lambda q: q[0].index,
    )
    cap, kept = engine.max_senders, []
    for queue in queues:
        chosen = None
        for c in queue:
            if chosen is None and len(kept) >= cap:
                verdicts[c.index] = _refusal(
                    c.index,
                    c.header.sender,
                    "over-capacity",
                    f"message from "
                    f"{c.header.sender!r}: {cap} senders of this frame were kept before it "
                    "(Limits.max_senders)",
                    c.header.group,
                )
            elif chosen is not None:
                verdicts[c.index] = _older(c, chosen)
            elif _verified(engine, c, verdicts):
                chosen = c
                kept.append(c)
    return sorted(kept, key=lambda c: c.index)


def _older(c: _Candidate, chosen: _Candidate) -> Verdict:
    """The verdict on a message of a sender whose newer message ``chosen`` the frame keeps."""
    h, same = c.header, c.header.timestamp == chosen.header.timestamp
    why = (
        f"a copy of message {chosen.index} of this frame"
        if same
        else f"message {chosen.index} of this frame, at {chosen.header.timestamp!r}, is newer"
    )
    return _refusal(
        c.index,
        h.sender,
        "replayed" if same else "superseded",
        f"message from {h.sender!r} at {h.timestamp!r}: {why}",
        h.group,
    )


def _verified(engine: "Engine", c: _Candidate, verdicts: list) -> bool:
    """Step 6 for ``c``: its signature verified and its payload decoded (``c.verified``), else its verdict set."""
    h = c.header
    try:
        engine.group_trust.check_signature(c.opened)
        msg = h.message(c.opened.message)
    except Refusal as r:
        verdicts[c.index] = _refusal(c.index, h.sender, r.reason, r.text, h.group)
        return False
    except MessageError as exc:
        verdicts[c.index] = _refusal(
            c.index, h.sender, "malformed", f"malformed message from {h.sender!r}: {exc}", h.group
        )
        return False
    msg = replace(msg, feature=np.asarray(msg.feature, np.float32))  # cast once: for the guard and the reverter
    c.verified = Verified(msg, c.credential, (h.group, h.sender, h.timestamp))
    return True


class _OwnViews:
    """The ego's own protocol feature in each pack's group, computed when first asked for (None without one)."""

    def __init__(self, engine: "Engine", own, own_protocol):
        self.engine, self.own, self.own_protocol, self._done = engine, own, own_protocol, {}

    def of(self, pack: "LoadedPack") -> np.ndarray | None:
        if pack.name not in self._done:
            self._done[pack.name] = self.engine.own_protocol(pack, self.own, self.own_protocol)
        return self._done[pack.name]


def _guarded(
    engine: "Engine", kept: list[_Candidate], verdicts: list, ego: np.ndarray, mines: _OwnViews
) -> list[_Candidate]:
    """Step 8: the messages the guards of their packs accept; verdicts updated. A group's messages are judged
    together: each is the others' witness (:meth:`Guard.decide`)."""
    by_pack: dict[str, list[_Candidate]] = {}
    for c in kept:
        by_pack.setdefault(c.pack.name, []).append(c)
    accepted = set()
    for cands in by_pack.values():
        pack = cands[0].pack
        if pack.guard is None or not engine.guard:
            why = (
                "not judged by a guard: Engine(guard=False)"
                if not engine.guard
                else f"not judged by a guard: pack {pack.name!r} was exported without a guard profile"
            )
            for c in cands:
                verdicts[c.index] = replace(verdicts[c.index], text=f"{verdicts[c.index].text}; {why}")
            accepted.update(c.index for c in cands)
            continue
        mine = mines.of(pack)
        views = [
            pack.guard.view(
                c.verified.message.feature[0],
                None if mine is None else message_theta(c.header.pose, ego, pack.protocol_spec),
                None if c.credential is None else c.credential.model,
            )  # as the authority admitted it
            for c in cands
        ]
        for c, j in zip(cands, pack.guard.decide(views, mine)):
            old = verdicts[c.index]
            verdicts[c.index] = replace(
                old,
                accepted=j.accepted,
                reason="accepted" if j.accepted else f"guard:{j.reason}",
                text=old.text if j.accepted else f"{old.text}; refused by the guard ({j.reason})",
                guard=j,
            )
            if j.accepted:
                accepted.add(c.index)
    return [c for c in kept if c.index in accepted]


def _aligned(engine: "Engine", kept: list[_Candidate], verdicts: list, ego: np.ndarray, at: float, mines) -> None:
    """Step 9: each kept message brought forward to ``at`` from its sender's previous message, and its pose
    corrected against the ego's own view; ``c.aligned`` set and the verdicts say what was done."""
    correctors: dict[str, object] = {}
    for c in kept:
        msg, head, pack = c.verified.message, c.header, c.pack
        feature, notes, moved, correction = msg.feature[0], [], None, None
        if engine.compensate_motion:
            before = earlier(engine.history_of(head.group, head.sender), head.timestamp)
            feature, flow = compensate(feature, head.pose, head.timestamp, before, at, pack.protocol_spec)
            if flow is not None:
                moved = at - head.timestamp
                notes.append(f"brought forward {moved * 1000:.0f} ms ({int(flow.moving.sum())} cells moving)")
        pose = head.pose
        mine = mines.of(pack) if engine.correct_poses else None
        if mine is not None:
            if pack.name not in correctors:
                correctors[pack.name] = corrector(mine, pack.protocol_spec, engine.correction_bounds)
            correction = correctors[pack.name].correct(feature, head.pose, ego)
            pose = correction.pose
            notes.append(_correction_note(correction))
        c.aligned = replace(msg, feature=feature[None], pose=tuple(pose))
        v = verdicts[c.index]
        text = "; ".join([v.text, *notes])
        verdicts[c.index] = replace(v, text=text, compensated_s=moved, correction=correction)


def _correction_note(c: Correction) -> str:
    dx, dy = c.shift_m
    if c.reason == "corrected":
        return f"pose corrected by ({dx:+.2f}, {dy:+.2f}) m"
    if c.reason == "beyond-bound":
        return f"pose not corrected: its best registration, ({dx:+.2f}, {dy:+.2f}) m, is beyond the bound"
    return "pose kept: " + (
        "in register with the ego's view" if c.reason == "in-register" else "nothing to register on"
    )


def _reverted(
    engine: "Engine", kept: list[_Candidate], verdicts: list, ego: np.ndarray
) -> tuple[np.ndarray | None, list[tuple[int, _Candidate]]]:
    """Step 10: the kept messages through their packs' ``reverter_warp`` (one batched call per group): the features
    (N, C, H, W) in order and, for each message whose feature is sound, (its row, the message)."""
    if not kept:
        return None, []
    by_pack: dict[str, list[int]] = {}
    for i, c in enumerate(kept):
        by_pack.setdefault(c.pack.name, []).append(i)
    out: np.ndarray | None = None
    for idx in by_pack.values():
        pack = kept[idx[0]].pack
        local = engine.revert_warp(pack, [kept[i].aligned or kept[i].verified.message for i in idx], ego)
        if out is None:
            out = np.empty((len(kept), *local.shape[1:]), np.float32)
        elif local.shape[1:] != out.shape[1:]:
            from .engine import EngineError  # the engine imports this module

            raise EngineError(
                f"group {pack.group!r} reverts to local shape {list(local.shape[1:])}, another group "
                f"of this frame to {list(out.shape[1:])}: a vehicle's packs share its local feature"
            )
        out[idx] = local
    sound = []
    for i, c in enumerate(kept):
        row = out[i]
        if float(np.abs(row).max(initial=0.0)) <= MAX_FEATURE_ABS:  # False for NaN too: max propagates it
            sound.append((i, c))
            continue
        verdicts[c.index] = replace(
            verdicts[c.index],
            accepted=False,
            reason="bad-feature",
            text=f"{verdicts[c.index].text}; its reverted local feature is not finite or beyond {MAX_FEATURE_ABS:g}",
        )
    return out, sound


def _remember(engine: "Engine", kept: list[tuple[int, _Candidate]], verdicts: list, now: float) -> list:
    """Step 11: the accepted messages into the replay cache, one by one (another thread may have taken one first),
    and into the engine's history of its senders' messages."""
    out = []
    for i, c in kept:
        try:
            engine.group_trust.admit([c.verified], now)
        except Refusal as r:
            verdicts[c.index] = replace(verdicts[c.index], accepted=False, reason=r.reason, text=r.text)
            continue
        engine.remember(c.header, c.verified.message.feature[0])
        out.append((i, c))
    return out


def _none(held: dict, features: np.ndarray | None) -> np.ndarray:
    """The features of a frame that kept no message: (0, C, H, W) when the vehicle's packs share one local shape."""
    if features is not None:
        return features[:0]
    shapes = {p.local_spec.shape for p in held.values()}
    return np.zeros((0, *shapes.pop()) if len(shapes) == 1 else (0,), np.float32)
