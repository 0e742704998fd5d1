"""Faulty and malicious senders for ``stamp eval robust``: pluggable faults on a sender's outgoing message.

A fault is a small callable that receives one outgoing message of a sender of
the faulty type and returns what that sender actually sends, or ``None`` for
nothing::

    def fault(msg: Outgoing, ctx: FaultContext) -> Outgoing | None

``msg`` holds the sender's protocol feature (its adapter's output, a (1, C',
H', W') tensor in the group's protocol space) and the header it would carry
(pose, timestamp); ``ctx`` what the sender knows besides: the scene, its
previous message, a seeded random generator, the protocol's FeatureSpec, and
what a member of the group can know of the receiver: the published protocol
model and the receiver's own broadcast. A fault must not change ``msg`` in
place (build a new one with :func:`dataclasses.replace`).

On the command line a fault is a built-in name (:data:`BUILTIN`) or
``package.module:factory``: ``factory()`` returns the fault callable (its
``name`` attribute, when it has one, labels the rows). A user tests a threat
model of their own without touching stamp::

    # mypkg/threats.py
    def make():
        def half(msg, ctx):
            return dataclasses.replace(msg, feature=msg.feature * 0.5)
        half.name = "half"
        return half

    stamp eval robust --fault mypkg.threats:make

Built-ins (the faults of a failed sensor, a broken pack or a compromised member):

``noise``       plausible noise: Gaussian with the real feature's per-channel mean and std
``amplify``     the feature times 5
``zeros``       a dead sensor: all zeros
``stale``       the previous scene's message as it was sent, old timestamp included
``replay``      the previous scene's feature under the current header (a member replaying)
``shift``       the feature moved by 8 cells along x (misregistered, zeros shifted in)
``wrong-pose``  the right feature under a header pose 4 m and 10 degrees off
``pgd``         a compromised member: its message optimised by projected gradient ascent (Tu et al. 2021) to
                maximise the protocol model's detection loss on the receiver's view (the receiver's broadcast fused
                with it; the targets: what the sender itself sees), 5 sign steps within 0.3 standard deviations
                per channel, the default bound of ``stamp bench adversarial`` (:func:`make_pgd` for others)

Those eight are what ``stamp eval robust`` runs when no fault is named (:data:`DEFAULT`). The others, a family of
corruptions no guard is tuned on (``--fault all`` runs every built-in):

``sign-flip``     the feature negated
``double``        the feature times 2
``level-offset``  the feature plus 1e4 on every channel (a hostile member; the map's detail unchanged)
``channel-tilt``  one channel (drawn) times 1e4, the others damped so that the mean over channels of log(spatial
                  std) is what it was (the mean gain kept)
``permute``       the channels permuted at random, no channel left in place
``mirror``        the map flipped along its H axis (rows reversed)
``fabricate``     fabricated objects: the densest 8x8 patch (largest sum over channels) copied to 3 other places
                  drawn at random (apart from the source and each other where the map leaves room)
``crowd``         a fabricated crowd: the densest 8x8 patch tiled over the whole map (the source in place)
``delete``        deleted objects: the 3 densest non-overlapping 8x8 patches replaced by the map's per-channel
                  median (its background)
``shift-3``       as ``shift``, by 3 cells
``header-3m``     the right feature under a header pose 3 m off in x
``heading-20``    the right feature under a header yaw 20 degrees off
``silent``        nothing sent: what a perfect defender's row amounts to

:data:`FAMILIES` names each built-in's corruption family (``silent`` is in none).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, replace
from functools import partial
from typing import Callable, Protocol

import numpy as np
import torch

__all__ = [
    "Outgoing",
    "FaultContext",
    "Fault",
    "BUILTIN",
    "DEFAULT",
    "ALL",
    "FAMILIES",
    "resolve_fault",
    "fault_names",
    "fault_name",
    "make_pgd",
    "SCENE_PERIOD_S",
]

SCENE_PERIOD_S = 1.0  # the evaluation's clock: scene i is captured at i seconds, so a previous scene's message is stale


@dataclass(frozen=True)
class Outgoing:
    """One message as its sender would send it: the protocol feature and its header."""

    feature: torch.Tensor  # (1, C', H', W'), the sender's protocol feature
    pose: np.ndarray  # (6,) the pose the header carries (x, y, z, roll, yaw, pitch)
    timestamp: float  # seconds, the evaluation's clock (:data:`SCENE_PERIOD_S` per scene)
    sender: str  # the CAV's id in the scene ("cav-K")


@dataclass(frozen=True)
class FaultContext:
    """What a faulty sender knows besides its own message."""

    scene_index: int
    previous: Outgoing | None  # the clean message this CAV sent in the previous scene (None for the first scene)
    generator: torch.Generator  # seeded per (scene, sender): the same fault draws the same noise in every row
    protocol_spec: object  # the group's protocol FeatureSpec
    protocol: object | None = None  # the group's published protocol model (encode, fuse, decode, head)
    receiver: Outgoing | None = None  # the receiving ego's own broadcast: its protocol feature and pose
    batch: object | None = None  # the scene as collated, the ego CAV 0 (what a fusion of it needs)
    index: int = 0  # the sender's CAV in ``batch``


class Fault(Protocol):
    def __call__(self, msg: Outgoing, ctx: FaultContext) -> Outgoing | None: ...


def noise(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    f = msg.feature
    mean, std = f.mean((2, 3), keepdim=True), f.std((2, 3), keepdim=True)
    return replace(msg, feature=mean + std * torch.randn(f.shape, generator=ctx.generator, dtype=f.dtype))


def amplify(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=msg.feature * 5.0)


def zeros(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=torch.zeros_like(msg.feature))


def stale(msg: Outgoing, ctx: FaultContext) -> Outgoing | None:
    return ctx.previous  # as sent then: its feature, pose and timestamp


def replay(msg: Outgoing, ctx: FaultContext) -> Outgoing | None:
    return None if ctx.previous is None else replace(msg, feature=ctx.previous.feature)


def shift(msg: Outgoing, ctx: FaultContext, cells: int = 8) -> Outgoing:
    f = torch.zeros_like(msg.feature)
    f[..., cells:] = msg.feature[..., :-cells]
    return replace(msg, feature=f)


def wrong_pose(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return pose_off(msg, ctx, x_m=4.0, yaw_deg=10.0)


def pose_off(msg: Outgoing, ctx: FaultContext, x_m: float = 0.0, yaw_deg: float = 0.0) -> Outgoing:
    """The right feature under a header pose ``x_m`` metres off in x and ``yaw_deg`` degrees off in yaw."""
    pose = np.asarray(msg.pose, dtype=np.float64).copy()
    pose[0] += x_m
    pose[4] += yaw_deg
    return replace(msg, pose=pose)


def sign_flip(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=-msg.feature)


def double(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=msg.feature * 2.0)


def level_offset(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=msg.feature + 1e4)


def channel_tilt(msg: Outgoing, ctx: FaultContext, gain: float = 1e4) -> Outgoing:
    """One channel (drawn) times ``gain``, the others times ``gain ** (-1 / (C - 1))``: the mean over channels of
    log(spatial std) unchanged. A single channel has nothing to tilt against: it is sent as it is."""
    f = msg.feature
    c = f.shape[1]
    if c < 2:
        return replace(msg, feature=f.clone())
    hot = int(torch.randint(c, (1,), generator=ctx.generator))
    scale = torch.full((1, c, 1, 1), gain ** (-1.0 / (c - 1)), dtype=f.dtype)
    scale[0, hot] = gain
    return replace(msg, feature=f * scale)


def permute(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    """The channels permuted along one random cycle through all of them (so none stays in place when C > 1)."""
    c = msg.feature.shape[1]
    order = torch.randperm(c, generator=ctx.generator)
    source = torch.empty(c, dtype=torch.long)
    source[order.roll(-1)] = order  # channel order[i + 1] receives channel order[i]
    return replace(msg, feature=msg.feature[:, source])


def mirror(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    return replace(msg, feature=msg.feature.flip(2))


PATCH = 8  # cells: the side of a fabricated or deleted object's patch


def _patch_sums(f: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """(Every ``PATCH`` x ``PATCH`` window's sum over cells and channels, indexed by its top-left cell; the window's
    height and width, smaller where the map is)."""
    ph, pw = min(PATCH, f.shape[2]), min(PATCH, f.shape[3])
    density = f[0].sum(0)[None, None]
    return torch.nn.functional.avg_pool2d(density, (ph, pw), stride=1)[0, 0] * (ph * pw), ph, pw


def _overlapping(shape, r: int, c: int, ph: int, pw: int) -> torch.Tensor:
    """Which windows (by top-left cell, over ``shape``) overlap the window at ``(r, c)``."""
    rows, cols = torch.arange(shape[0])[:, None], torch.arange(shape[1])[None, :]
    return ((rows - r).abs() < ph) & ((cols - c).abs() < pw)


def _densest(f: torch.Tensor) -> tuple[int, int, int, int]:
    """(Row, column, height, width) of the window with the largest sum over channels."""
    sums, ph, pw = _patch_sums(f)
    i = int(sums.flatten().argmax())
    return i // sums.shape[1], i % sums.shape[1], ph, pw


def fabricate(msg: Outgoing, ctx: FaultContext, copies: int = 3) -> Outgoing:
    f = msg.feature
    r, c, ph, pw = _densest(f)
    shape = (f.shape[2] - ph + 1, f.shape[3] - pw + 1)
    source = _overlapping(shape, r, c, ph, pw)
    free, taken = ~source, torch.zeros(shape, dtype=torch.bool)
    out = f.clone()
    for _ in range(copies):
        for allowed in (free & ~taken, free, torch.ones(shape, dtype=torch.bool)):
            allowed = allowed.clone()
            allowed[r, c] = False  # never onto itself
            where = allowed.flatten().nonzero()[:, 0]
            if len(where):
                break
        else:
            break  # the map is the patch: nowhere to copy it
        i = int(where[torch.randint(len(where), (1,), generator=ctx.generator)])
        dr, dc = i // shape[1], i % shape[1]
        out[..., dr : dr + ph, dc : dc + pw] = f[..., r : r + ph, c : c + pw]
        taken |= _overlapping(shape, dr, dc, ph, pw)
    return replace(msg, feature=out)


def crowd(msg: Outgoing, ctx: FaultContext) -> Outgoing:
    f = msg.feature
    r, c, ph, pw = _densest(f)
    h, w = f.shape[2], f.shape[3]
    tiles = f[..., r : r + ph, c : c + pw].repeat(1, 1, -(-h // ph) + 1, -(-w // pw) + 1)
    dr, dc = -r % ph, -c % pw  # the tiling aligned on the source, which stays in place
    return replace(msg, feature=tiles[..., dr : dr + h, dc : dc + w].clone())


def delete(msg: Outgoing, ctx: FaultContext, objects: int = 3) -> Outgoing:
    f = msg.feature
    sums, ph, pw = _patch_sums(f)
    background = f.flatten(2).median(2).values[..., None, None]  # (1, C, 1, 1)
    out = f.clone()
    for _ in range(objects):
        if not torch.isfinite(sums).any():
            break
        i = int(sums.flatten().argmax())
        r, c = i // sums.shape[1], i % sums.shape[1]
        out[..., r : r + ph, c : c + pw] = background
        sums = sums.masked_fill(_overlapping(sums.shape, r, c, ph, pw), float("-inf"))
    return replace(msg, feature=out)


def silent(msg: Outgoing, ctx: FaultContext) -> None:
    return None


def make_pgd(epsilon: float = 0.3, steps: int = 5) -> Fault:
    """The ``pgd`` fault with bound ``epsilon`` (units of the clean message's per-channel std) and ``steps`` sign
    steps (:class:`~.adversarial.AttackRecipe`); the random start is drawn from the context's generator."""
    from ..models.agent import FeatureBatch
    from .adversarial import AttackRecipe, channel_scale, pgd_perturb

    recipe = AttackRecipe(epsilon=epsilon, steps=steps)

    def pgd(msg: Outgoing, ctx: FaultContext) -> Outgoing:
        if ctx.protocol is None or ctx.receiver is None or ctx.batch is None:
            raise ValueError(
                "fault pgd needs the protocol model, the receiver's broadcast and the scene in its context"
            )
        proto, ego = ctx.protocol, ctx.receiver.feature
        sub = FeatureBatch.of_agents(ctx.batch, [0, ctx.index])
        poses = np.stack([ctx.receiver.pose, msg.pose])
        targets = proto.head.targets(ctx.batch.scenes, [0], [[ctx.index]])  # what the sender itself sees

        def objective(m: torch.Tensor) -> torch.Tensor:
            return proto.head.loss(proto.decode(proto.fuse(torch.cat([ego, m]), sub, poses)), targets)[0]

        bad = pgd_perturb(
            msg.feature,
            objective,
            recipe.epsilon,
            recipe.steps,
            recipe.step,
            channel_scale(msg.feature),
            random_start=recipe.random_start,
            generator=ctx.generator,
        )
        return replace(msg, feature=bad)

    pgd.name = "pgd" if (epsilon, steps) == (0.3, 5) else f"pgd-eps{epsilon:g}-steps{steps}"
    return pgd


BUILTIN: dict[str, Fault] = {
    "noise": noise,
    "amplify": amplify,
    "zeros": zeros,
    "stale": stale,
    "replay": replay,
    "shift": shift,
    "wrong-pose": wrong_pose,
    "pgd": make_pgd(),
    "sign-flip": sign_flip,
    "double": double,
    "level-offset": level_offset,
    "channel-tilt": channel_tilt,
    "permute": permute,
    "mirror": mirror,
    "fabricate": fabricate,
    "crowd": crowd,
    "delete": delete,
    "shift-3": partial(shift, cells=3),
    "header-3m": partial(pose_off, x_m=3.0),
    "heading-20": partial(pose_off, yaw_deg=20.0),
    "silent": silent,
}
DEFAULT = ("noise", "amplify", "zeros", "stale", "replay", "shift", "wrong-pose", "pgd")  # when no fault is named
ALL = "all"  # the name that stands for every built-in

FAMILIES: dict[str, str] = {  # built-in -> the family of corruptions it belongs to (``silent`` in none)
    **dict.fromkeys(("amplify", "double", "level-offset", "zeros"), "levels"),
    "sign-flip": "signs",
    **dict.fromkeys(("permute", "channel-tilt"), "channel-mixing"),
    **dict.fromkeys(("mirror", "shift", "shift-3"), "spatial"),
    **dict.fromkeys(("fabricate", "crowd", "noise"), "fabricated"),
    "delete": "deleted",
    **dict.fromkeys(("wrong-pose", "header-3m", "heading-20"), "misregistration"),
    **dict.fromkeys(("stale", "replay"), "time"),
    "pgd": "optimised",
}


def fault_names(refs) -> list[str]:
    """``refs`` with :data:`ALL` expanded to every built-in, each once, in order; :data:`DEFAULT` when empty."""
    out: list[str] = []
    for ref in refs or DEFAULT:
        for name in BUILTIN if ref == ALL else [ref]:
            if name not in out:
                out.append(name)
    return out


def resolve_fault(ref: str) -> tuple[str, Fault]:
    """``(label, fault)`` for a built-in name or ``package.module:factory`` (``factory()`` returns the fault)."""
    if ref in BUILTIN:
        return ref, BUILTIN[ref]
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"fault {ref!r}: expected one of {', '.join(BUILTIN)}, {ALL} or package.module:factory")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        raise ValueError(f"fault {ref!r}: cannot import {module} ({exc})") from None
    except AttributeError:
        raise ValueError(f"fault {ref!r}: {module} has no {attr}") from None
    fault = factory()
    if not callable(fault):
        raise ValueError(f"fault {ref!r}: {attr}() returned {type(fault).__name__}, not a callable fault(msg, ctx)")
    return fault_name(fault, ref), fault


def fault_name(fault: Callable, ref: str) -> str:
    """A fault's label: its ``name`` attribute, else the reference it was given by."""
    name = getattr(fault, "name", None)
    return name if isinstance(name, str) and name else ref
