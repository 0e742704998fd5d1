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
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, replace
from typing import Callable, Protocol

import numpy as np
import torch

__all__ = ["Outgoing", "FaultContext", "Fault", "BUILTIN", "resolve_fault", "fault_name", "make_pgd", "SCENE_PERIOD_S"]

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
    pose = np.asarray(msg.pose, dtype=np.float64).copy()
    pose[0] += 4.0
    pose[4] += 10.0
    return replace(msg, pose=pose)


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
}


def resolve_fault(ref: str) -> tuple[str, Fault]:
    """``(label, fault)`` for a built-in name or ``package.module:factory`` (``factory()`` returns the fault)."""
    if ref in BUILTIN:
        return ref, BUILTIN[ref]
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"fault {ref!r}: expected one of {', '.join(BUILTIN)} or package.module:factory")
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
