"""The vehicle engine: many group packs in one process, in onnxruntime (no torch).

A vehicle belongs to one or more collaboration groups and holds one pack per
group. For each group the engine turns the vehicle's local BEV feature into a
broadcast message (adapter) and received messages back into local features in
the ego's frame: the pack's ``reverter_warp``, the reverter and the warp by the
relative pose over the FeatureSpec's metric extent in one onnxruntime call per
group and frame (:meth:`Engine.receive`, messages of several groups at once).

Messages are encoded by the codec the sender asks for, under an optional byte
budget per message (:mod:`stamp_deploy.runtime.compress` picks the densest
encoding that fits); :meth:`Engine.broadcast` says what it chose. A receiver
decodes every codec it knows and refuses the others.

Packs are loaded only after the checks of :mod:`stamp_deploy.pack.integrity`
(and a trusted signature, if a key is configured); the bytes handed to
onnxruntime are the bytes whose digest was checked. All sessions share one
global onnxruntime thread pool (set once, before the first session), and
``InferenceSession.run`` is thread-safe, so one engine serves many threads.

Messages are authenticated (:mod:`stamp_deploy.runtime.trust`): the engine
trusts each group's authority key (:meth:`Engine.trust_group`) and loads its
revocation lists (:meth:`Engine.load_revocations`); with an identity for a
group (:meth:`Engine.identify`: the member's private key and credential) it
signs what it broadcasts there. :meth:`Engine.receive` is the one call a
vehicle makes per frame: every message is accepted or refused on its own, with
a :class:`Verdict` saying why (signature and credential, freshness and replay,
pack, bounds, one message per sender, the pack's guard, the reverted feature;
:mod:`stamp_deploy.runtime.reception`), and only the accepted ones are
reverted, warped and returned. Unsigned (version-1) messages are read only by
an ``Engine(accept_unsigned=True)``; ``freshness_s=None`` turns the freshness
and replay checks off (a lab replaying recorded or synthetic traffic).
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import onnxruntime as ort

from ..atomic import sha256_bytes
from ..pack.integrity import require_intact
from ..pack.io import DTYPES, MANIFEST_DTYPES, PAIR
from ..pack.manifest import Manifest, ModelEntry, PackError
from ..results import machine_summary
from ..spec import FeatureSpec
from .alignment import Bounds
from .codecs import DTYPE_CODECS
from .compress import Encoding, compress
from .fusion import FusionDecoderSession
from .golden import golden_error
from .guard import Guard, message_theta
from .message import Message, MessageError
from .reception import Limits, Reception, Verdict, receive_frame
from .sessions import ORT_ERRORS, new_session, use_global_pool
from .trust import Credential, GroupTrust, Identity, RevocationList, TrustError
from .wire import show as _show

__all__ = [
    "Engine",
    "LoadedPack",
    "EngineError",
    "ModelFailure",
    "Broadcast",
    "Reception",
    "Verdict",
    "Limits",
    "PRECISIONS",
]

HISTORY_PER_SENDER = 3  # a sender's messages an engine remembers: 300 ms at 10 Hz, what motion is estimated over

PRECISIONS = {
    "fp32": "",
    **{t.key: f".{t.key}" for t in PAIR.twins},
}  # which models of a pack an engine runs: model key suffix


@dataclass(frozen=True)
class Broadcast:
    """A message to broadcast and how it was encoded."""

    wire: bytes
    encoding: Encoding  # its ``bytes`` and ``budget`` are the whole message's, signature and credential included
    trust_bytes: int = 0  # what the signed envelope added (0: unsigned)


class EngineError(ValueError):
    """A request the engine refuses: unknown pack or group, or inputs that do not fit."""


class ModelFailure(EngineError):
    """onnxruntime failed on inputs that passed their checks: the pack's or the machine's fault, not the caller's."""


@dataclass
class LoadedPack:
    manifest: Manifest
    path: Path
    sessions: dict[
        str, ort.InferenceSession
    ]  # "adapter", "reverter", "reverter_warp" (fp32, or the fp16/int8 twins when asked)
    entries: dict[str, ModelEntry]
    fallback: str | None = None  # why the fp32 models run instead of the int8 twins asked for
    guard: Guard | None = (
        None  # the guard against faulty senders, from the manifest's profile (None: the pack has none)
    )

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def group(self) -> str:
        return self.manifest.group

    @property
    def local_spec(self) -> FeatureSpec:
        return self.manifest.agent.feature_spec

    @property
    def protocol_spec(self) -> FeatureSpec:
        return self.manifest.protocol.feature_spec


class Engine:
    """Load, unload and run group packs. ``threads``: size of the shared intra-op pool.

    ``precision`` picks the models run from each pack: ``fp32``, or the
    ``fp16`` or ``int8`` twins (``fp16=True`` is the same as ``precision="fp16"``).
    ``int8_fallback="fp32"``: a pack whose int8 twins fail their check on this
    CPU runs its fp32 models instead of being refused. ``trust``: the public key
    that signs packs (``stamp keys generate``).

    Received messages (see the module docstring): ``accept_unsigned`` reads
    version-1 messages without a signature; ``freshness_s`` is how old a message
    may be (None: no freshness nor replay checks), ``skew_s`` the clock skew
    allowed; ``clock`` the time now in seconds since the epoch (what a ``now``
    left out of :meth:`receive` means, and a broadcast's default timestamp);
    ``limits`` the bounds of a frame (:class:`Limits`). ``guard=False`` leaves the
    packs' guards out, for a lab measuring collaboration without them (every
    verdict says so); a vehicle keeps the default.

    Time and pose (:mod:`.motion`, :mod:`.alignment`): ``compensate_motion`` brings
    each message forward from its capture time to the ego's frame time, from the
    motion since one of its sender's earlier messages (the engine remembers the
    last :data:`HISTORY_PER_SENDER` accepted messages of at most ``history``
    senders); ``correct_poses`` registers
    each message against the ego's own view, when :meth:`receive` is given it,
    within ``correction_bounds``.
    """

    def __init__(
        self,
        threads: int = 2,
        trust: str | Path | None = None,
        fp16: bool = False,
        optimization: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        precision: str | None = None,
        int8_fallback: str | None = None,
        accept_unsigned: bool = False,
        freshness_s: float | None = 0.2,
        skew_s: float = 0.05,
        clock: Callable[[], float] = time.time,
        limits: Limits | None = None,
        guard: bool = True,
        compensate_motion: bool = True,
        correct_poses: bool = True,
        correction_bounds: Bounds | None = None,
        history: int = 64,
    ):
        if precision is not None and precision not in PRECISIONS:
            raise EngineError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
        if int8_fallback not in (None, "fp32"):
            raise EngineError(f"int8_fallback {int8_fallback!r}: expected None (refuse) or 'fp32'")
        self.int8_fallback = int8_fallback
        if fp16 and precision not in (None, "fp16"):
            raise EngineError(f"fp16=True contradicts precision={precision!r}")
        self.precision = precision or ("fp16" if fp16 else "fp32")
        self.threads = use_global_pool(threads)
        self.trust = Path(trust) if trust else None
        self.fp16 = self.precision == "fp16"
        self.optimization = optimization
        self._packs: dict[str, LoadedPack] = {}
        self._agent: FusionDecoderSession | None = None  # the vehicle's own fusion + decoder, if loaded
        self._lock = threading.RLock()
        try:
            self.group_trust = GroupTrust(window_s=freshness_s, skew_s=skew_s, accept_unsigned=accept_unsigned)
        except TrustError as exc:
            raise EngineError(str(exc)) from None
        if not callable(clock):
            raise EngineError(f"clock must be a callable returning seconds since the epoch, got {type(clock).__name__}")
        self.clock = clock
        if limits is not None and not isinstance(limits, Limits):
            raise EngineError(f"limits must be a Limits, got {type(limits).__name__}")
        self.limits = limits or Limits()
        self.guard = bool(guard)
        self.compensate_motion, self.correct_poses = bool(compensate_motion), bool(correct_poses)
        if correction_bounds is not None and not isinstance(correction_bounds, Bounds):
            raise EngineError(f"correction_bounds must be a Bounds, got {type(correction_bounds).__name__}")
        self.correction_bounds = correction_bounds or Bounds()
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise EngineError(f"history must be a positive number of senders, got {history!r}")
        self._history: OrderedDict[tuple[str, str], list] = OrderedDict()
        self._history_size = history
        self._identities: dict[str, Identity] = {}  # group -> what this vehicle signs its messages there with

    # -- loading ---------------------------------------------------------------------------
    def _session(self, pack_dir: Path, entry: ModelEntry) -> ort.InferenceSession:
        data = (pack_dir / entry.file).read_bytes()
        if sha256_bytes(data) != entry.sha256:  # the bytes we run are the bytes we checked
            raise PackError(f"{pack_dir / entry.file}: changed while loading (sha256 mismatch)")
        return new_session(data, optimization=self.optimization)

    def load(self, pack_dir: str | Path, trust: str | Path | None = None) -> LoadedPack:
        """Check and load a pack; replaces a loaded pack of the same name. One pack per group.

        int8 twins are checked on this CPU first (:mod:`.golden`): one whose golden error exceeds the
        tolerance its manifest records is refused, or with ``int8_fallback="fp32"`` replaced by the
        pack's fp32 models (``LoadedPack.fallback`` says why)."""
        pack_dir = Path(pack_dir)
        manifest = require_intact(pack_dir, trust or self.trust)
        entries, sessions = self._models(pack_dir, manifest, PRECISIONS[self.precision])
        fallback = None
        if self.precision == "int8":
            problem = _int8_problem(pack_dir, manifest, entries, sessions)
            if problem is not None and self.int8_fallback is None:
                raise PackError(
                    f"{pack_dir}: int8 twins refused on this CPU: {problem}; load it with "
                    "Engine(precision='int8', int8_fallback='fp32') or export it without --int8"
                )
            if problem is not None:
                fallback = f"int8 twins refused on this CPU, running fp32: {problem}"
                entries, sessions = self._models(pack_dir, manifest, PRECISIONS["fp32"])
        pack = LoadedPack(manifest, pack_dir, sessions, entries, fallback, _guard(pack_dir, manifest))
        with self._lock:
            clash = next((p for p in self._packs.values() if p.group == pack.group and p.name != pack.name), None)
            if clash is not None:
                raise EngineError(
                    f"{pack_dir}: group {pack.group!r} is already served by pack {clash.name!r}; unload it first"
                )
            self._packs[pack.name] = pack
        return pack

    def _models(self, pack_dir: Path, manifest: Manifest, suffix: str) -> tuple[dict, dict]:
        """(entries, sessions) by role of the models with key suffix ``suffix`` ("" for fp32, ".int8", ...)."""
        entries = {}
        for role in PAIR.roles:
            key = role + suffix
            if key not in manifest.models:
                raise PackError(f"{pack_dir}: no {key} model (export it with --{suffix[1:] or 'fp32'})")
            entries[role] = manifest.models[key]
        return entries, {role: self._session(pack_dir, e) for role, e in entries.items()}

    def unload(self, name: str) -> None:
        with self._lock:
            if name not in self._packs:
                raise EngineError(f"no pack named {name!r} is loaded (loaded: {', '.join(self._packs) or 'none'})")
            del self._packs[name]

    @property
    def packs(self) -> dict[str, LoadedPack]:
        with self._lock:
            return dict(self._packs)

    def pack(self, name: str) -> LoadedPack:
        with self._lock:
            if name not in self._packs:
                raise EngineError(f"no pack named {name!r} is loaded (loaded: {', '.join(self._packs) or 'none'})")
            return self._packs[name]

    def for_group(self, group: str) -> LoadedPack:
        with self._lock:
            for p in self._packs.values():
                if p.group == group:
                    return p
        raise EngineError(
            f"this vehicle holds no pack for group {group!r} (groups: {', '.join(sorted(self.groups)) or 'none'})"
        )

    @property
    def groups(self) -> set[str]:
        with self._lock:
            return {p.group for p in self._packs.values()}

    # -- group trust -------------------------------------------------------------------------
    def trust_group(self, group: str, authority_public_key: str | Path) -> str:
        """Trust ``group``'s authority key (``stamp group authority``) to issue its members' credentials; returns
        the key id (hex). Messages of a group with no trusted authority are refused as ``non-member``."""
        return self.group_trust.trust(group, _existing(authority_public_key, "authority public key"))

    def load_revocations(self, path: str | Path) -> RevocationList:
        """Load a group authority's revocation list (``stamp group revoke``); a newer list replaces the one held."""
        return self.group_trust.load_revocations(_existing(path, "revocation list"))

    def identify(self, group: str, private_key_path: str | Path, credential_path: str | Path) -> Credential:
        """Sign what this vehicle broadcasts in ``group`` with its private key, sending its credential
        (``stamp group credential``) along; returns the credential."""
        identity = Identity.load(private_key_path, credential_path)
        c = identity.credential
        if c.group != group:
            raise EngineError(f"{credential_path}: a credential for group {c.group!r}, not {group!r}")
        with self._lock:
            self._identities[group] = identity
        return c

    def identity(self, group: str) -> Identity | None:
        with self._lock:
            return self._identities.get(group)

    # -- running -----------------------------------------------------------------------------
    def run(self, name: str, role: str, x: np.ndarray, *more: np.ndarray) -> np.ndarray:
        """Run a pack's ``adapter``, ``reverter`` or ``reverter_warp`` on (N, C, H, W) input (``reverter_warp``:
        and (N, 2, 3) ``theta``), each input checked against the manifest."""
        pack = self.pack(name)
        if role not in pack.sessions:
            raise EngineError(f"pack {name!r} has no model {role!r} ({', '.join(pack.sessions)})")
        entry = pack.entries[role]
        arrays = (x, *more)
        if len(arrays) != len(entry.inputs):
            raise EngineError(
                f"{name}.{role}: takes {len(entry.inputs)} input(s) "
                f"({', '.join(t.name for t in entry.inputs)}), got {len(arrays)}"
            )
        for a, want in zip(arrays, entry.inputs):
            _check_input(f"{name}.{role}", a, want, x.shape[0] if isinstance(x, np.ndarray) and x.ndim else None)
        try:
            return pack.sessions[role].run(None, {t.name: a for t, a in zip(entry.inputs, arrays)})[0]
        except ORT_ERRORS as exc:
            raise ModelFailure(
                f"{name}.{role}: onnxruntime failed on inputs of shape "
                f"{', '.join(str(list(a.shape)) for a in arrays)}: {_first_line(exc)}"
            ) from None

    def broadcast(
        self,
        group: str,
        local_bev: np.ndarray,
        sender: str,
        pose: Sequence[float],
        timestamp: float | None = None,
        codec: str = "fp16",
        budget_bytes: int | None = None,
        threshold: float | None = None,
        confidence: np.ndarray | None = None,
    ) -> Broadcast:
        """The broadcast message for ``local_bev`` (1, C, H, W) in ``group``'s protocol space, and how it was encoded.

        ``codec``: fp32, fp16, int8, sparse-fp32, sparse-fp16, sparse-int8 or
        auto; ``budget_bytes``: the most bytes the message may have (the
        densest encoding that fits is sent); ``threshold``: for sparse codecs,
        send the cells whose saliency exceeds it; ``confidence``: the sender's
        (H, W) confidence map as saliency instead of the feature's deviation
        from its background (see :mod:`stamp_deploy.runtime.compress`).
        """
        pack = self.for_group(group)
        p = pack.manifest.protocol
        identity, inner_budget = self.identity(group), budget_bytes
        if identity is not None:
            c = identity.credential
            if str(sender) != c.member:
                raise EngineError(
                    f"sender {str(sender)!r}: this vehicle's credential for group {group!r} is {c.member!r}'s"
                )
            if (p.id, p.version) != (c.protocol_id, c.protocol_version):
                raise EngineError(
                    f"group {group!r}'s pack speaks {p.id} v{p.version}, this vehicle's credential is for "
                    f"{c.protocol_id} v{c.protocol_version}"
                )
            if budget_bytes is not None:
                inner_budget = budget_bytes - identity.overhead
        protocol_bev = self.run(pack.name, "adapter", np.asarray(local_bev, dtype=np.float32))
        if protocol_bev.shape[0] != 1:
            raise EngineError(f"adapt sends one feature map per message, got a batch of {protocol_bev.shape[0]}")
        msg = Message(
            p.id,
            p.version,
            group,
            str(sender),
            self._now(timestamp, "timestamp"),
            tuple(self._ego(pose, "pose")),
            protocol_bev,
        )
        try:
            wire, encoding = compress(msg, codec, inner_budget, threshold, confidence)
        except MessageError as exc:
            less = (
                f" (the budget less the {identity.overhead} bytes of signature and credential)"
                if identity and budget_bytes
                else ""
            )
            raise EngineError(f"cannot encode the message for group {group!r}{less}: {exc}") from None
        if identity is None:
            return Broadcast(wire, encoding)
        signed = identity.sign(wire)
        return Broadcast(signed, replace(encoding, bytes=len(signed), budget=budget_bytes), identity.overhead)

    def adapt(
        self,
        group: str,
        local_bev: np.ndarray,
        sender: str,
        pose: Sequence[float],
        timestamp: float | None = None,
        dtype: str | None = None,
        codec: str | None = None,
        budget_bytes: int | None = None,
    ) -> bytes:
        """The broadcast message's bytes (see :meth:`broadcast`); ``dtype`` float32/float16 is the raw codec of that dtype
        (the default: fp16)."""
        if dtype is not None:
            if dtype not in MANIFEST_DTYPES:  # a tuple: an unhashable dtype is refused here too
                raise EngineError(f"dtype {dtype!r}: expected float32 or float16 (other codecs: codec=...)")
            if codec is not None and codec != DTYPE_CODECS[dtype]:
                raise EngineError(f"dtype={dtype!r} contradicts codec={codec!r}")
            codec = DTYPE_CODECS[dtype]
        return self.broadcast(group, local_bev, sender, pose, timestamp, codec or "fp16", budget_bytes).wire

    def receive(
        self,
        messages: Sequence[bytes],
        ego_pose: Sequence[float],
        now: float | None = None,
        own: np.ndarray | None = None,
        own_protocol: np.ndarray | None = None,
        at: float | None = None,
    ) -> Reception:
        """One frame's received messages, of any of this vehicle's groups, each accepted or refused on its own: the
        accepted ones as local features in the ego's frame (``features``, (A, C, H, W) in the order given;
        (0, C, H, W) when none is) and a :class:`Verdict` for every message. ``now``: the receiver's time (default
        ``clock()``). The steps and bounds: :mod:`stamp_deploy.runtime.reception`.

        The guard of each message's pack judges the authenticated messages before any reverter runs: the
        plausibility of the protocol feature and, with ``own_protocol`` (the ego's own protocol feature,
        (1, C', H', W'), as its broadcast computed it) or ``own`` (the ego's local map, (1, C, H, W), adapted by
        each message's pack once per frame), its agreement with the ego's view, its witnesses and its registration
        (:mod:`.guard`); the same view corrects the messages' poses. ``at``: the ego's frame time, the capture time
        of its own map and ``ego_pose`` (default ``now``), to which the messages are brought forward. A bad message
        never raises; a bad ``ego_pose``, ``now``, ``at``, ``own`` or ``own_protocol`` does."""
        if isinstance(messages, (bytes, bytearray, memoryview, str)) or not isinstance(messages, Sequence):
            raise EngineError(
                f"messages must be a list of the frame's messages (bytes), got {type(messages).__name__}: "
                "receive([wire], ego_pose) for one"
            )
        ego, now = self._ego(ego_pose), self._now(now)
        at = now if at is None else self._now(at, "at")
        return receive_frame(self, messages, ego, now, own, own_protocol, at)

    def history_of(self, group: str, sender: str) -> list[tuple]:
        """The last :data:`HISTORY_PER_SENDER` accepted messages of ``sender`` in ``group``, oldest first, as
        (protocol feature (C, H, W), pose, capture time) each."""
        with self._lock:
            return list(self._history.get((group, sender), ()))

    def remember(self, header, feature: np.ndarray) -> None:
        """Keep an accepted message among its sender's last ones (the sender heard of longest ago forgotten beyond
        ``history`` senders); a message not newer than the newest kept is not kept."""
        key = (header.group, header.sender)
        with self._lock:
            kept = self._history.setdefault(key, [])
            if kept and kept[-1][2] >= header.timestamp:
                return
            kept.append((np.asarray(feature, np.float32), tuple(header.pose), float(header.timestamp)))
            del kept[:-HISTORY_PER_SENDER]
            self._history.move_to_end(key)
            while len(self._history) > self._history_size:
                self._history.popitem(last=False)

    def forget(self) -> None:
        """Forget every sender's previous message (a new drive, or a replayed recording)."""
        with self._lock:
            self._history.clear()

    @property
    def max_senders(self) -> int:
        """The most messages a frame keeps: :attr:`Limits.max_senders`, and no more than the agent pack's fusion
        layer takes besides the ego."""
        agent = self._agent
        fusable = agent.manifest.model.max_agents - 1 if agent is not None else self.limits.max_senders
        return max(1, min(self.limits.max_senders, fusable))

    def _ego(self, ego_pose: Sequence[float], what: str = "ego_pose") -> np.ndarray:
        """``ego_pose`` as 6 float64 numbers, finite and within the engine's :class:`Limits`, else EngineError."""
        try:
            ego = np.asarray(ego_pose, dtype=np.float64)
        except (TypeError, ValueError):
            ego = np.full(1, np.nan)
        if ego.shape != (6,) or not np.isfinite(ego).all():
            raise EngineError(f"{what} must be 6 finite numbers (x, y, z, roll, yaw, pitch), got {_show(ego_pose)}")
        problem = self.limits.pose_problem(ego)
        if problem is not None:
            raise EngineError(f"{what} {list(ego)} has {problem} (Engine limits)")
        return ego

    def _now(self, now: float | None, what: str = "now") -> float:
        t = self.clock() if now is None else now
        if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t):
            raise EngineError(f"{what} must be a finite number of seconds since the epoch, got {_show(t)}")
        return float(t)

    def revert_warp(self, pack: LoadedPack, msgs: list[Message], ego: np.ndarray) -> np.ndarray:
        """One group's messages through its ``reverter_warp``: one batched onnxruntime call."""
        spec = pack.local_spec
        x = np.concatenate([m.feature for m in msgs], dtype=np.float32)  # one pass: cast while stacking
        theta = np.stack([message_theta(m.pose, ego, spec) for m in msgs])
        return self.run(pack.name, "reverter_warp", x, theta.astype(np.float32))

    def own_protocol(
        self, pack: LoadedPack, own: np.ndarray | None, own_protocol: np.ndarray | None
    ) -> np.ndarray | None:
        """(C', H', W'): the ego's own protocol feature in ``pack``'s group (given, or its local map ``own`` through
        the pack's adapter); None without either."""
        if own_protocol is not None:
            x, want, name = own_protocol, pack.protocol_spec.shape, "own_protocol"
        elif own is not None:
            x, want, name = own, pack.local_spec.shape, "own"
        else:
            return None
        x = np.asarray(x, dtype=np.float32)
        if x.shape != (1, *want) or not np.isfinite(x).all():
            raise EngineError(
                f"{name} must be the ego's finite {'protocol feature' if name == 'own_protocol' else 'local map'} "
                f"of shape [1, {', '.join(map(str, want))}] for group {pack.group!r}, got {list(x.shape)}"
            )
        return (x if name == "own_protocol" else self.run(pack.name, "adapter", x))[0]

    # -- the vehicle's own fusion and decoder ----------------------------------------------
    def load_agent(self, pack_dir: str | Path, trust: str | Path | None = None) -> FusionDecoderSession:
        """Check and load the vehicle's agent pack (its fusion layer + decoder); replaces a loaded one."""
        agent = FusionDecoderSession(pack_dir, trust or self.trust, self.optimization)
        with self._lock:
            self._agent = agent
        return agent

    @property
    def agent(self) -> FusionDecoderSession | None:
        return self._agent

    def fuse_decode(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """Fuse one scene (ego first, then what :meth:`receive` returned) and decode, in onnxruntime."""
        if self._agent is None:
            raise EngineError("no agent pack loaded (Engine.load_agent, from `stamp export-agent`)")
        try:
            return self._agent.run(features)
        except ValueError as exc:
            raise EngineError(str(exc)) from None


def _guard(pack_dir: Path, manifest: Manifest) -> Guard | None:
    """The pack's guard, from its manifest's profile (validated with the manifest; one for another channel count
    refuses the pack)."""
    if manifest.guard is None:
        return None
    channels = manifest.protocol.feature_spec.shape[0]
    if manifest.guard.channels != channels:
        raise PackError(
            f"{pack_dir}: manifest guard: basis of {manifest.guard.channels} channels, "
            f"the pack's protocol feature has {channels}"
        )
    return Guard(manifest.guard)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def _existing(path: str | Path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such {what} file")
    return p


def _check_input(where: str, a, want, batch: int | None) -> None:
    """One input of a pack model against its manifest entry: dtype, shape (batch as the first input's), finite."""
    if not isinstance(a, np.ndarray) or a.dtype != DTYPES[want.dtype].numpy:
        raise EngineError(
            f"{where}: input {want.name} must be {want.dtype}, got {a.dtype if isinstance(a, np.ndarray) else type(a).__name__}"
        )
    if (
        a.ndim != len(want.shape)
        or list(a.shape[1:]) != want.shape[1:]
        or a.shape[0] < 1
        or (want.shape[0] != -1 and a.shape[0] != want.shape[0])
        or (batch is not None and a.shape[0] != batch)
    ):
        raise EngineError(
            f"{where}: input {want.name} must have shape {want.shape} (-1: any batch, the same for every "
            f"input), got {list(a.shape)}"
        )
    if not np.isfinite(a).all():
        raise EngineError(f"{where}: input {want.name} has NaN or infinite values")


def _int8_problem(
    pack_dir: Path, manifest: Manifest, entries: dict[str, ModelEntry], sessions: dict[str, ort.InferenceSession]
) -> str | None:
    """Why the int8 twins may not run on this CPU (their golden error above the manifest's tolerance), or None."""
    from safetensors.numpy import load

    check = (manifest.int8 or {}).get("golden_check")
    if not isinstance(check, dict) or not isinstance(check.get("load_tolerance"), dict):
        return "the manifest records no golden check of its int8 twins (export it again with this stamp)"
    data = (pack_dir / manifest.golden.file).read_bytes()
    if sha256_bytes(data) != manifest.files[manifest.golden.file]:
        raise PackError(f"{pack_dir / manifest.golden.file}: changed while loading (sha256 mismatch)")
    golden = load(data)
    worst = []
    for role, entry in entries.items():
        key = f"{role}.int8"
        tolerance = check["load_tolerance"].get(key)
        if not isinstance(tolerance, (int, float)):
            return f"no load tolerance for {key} in the manifest"
        err = golden_error(sessions[role], golden, role, [t.name for t in entry.inputs])
        if not err <= tolerance:
            worst.append(f"{key} error {err:.4g} of the largest output > {tolerance:.4g}")
    if worst:
        return (
            f"{'; '.join(worst)} (measured on {machine_summary()}; the export measured "
            f"{', '.join(f'{k} {v:.4g}' for k, v in check.get('max_rel', {}).items())} on {check.get('cpu', 'an unknown CPU')})"
        )
    return None
