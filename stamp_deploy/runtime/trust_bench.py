"""``stamp bench trust``: what authenticating a wire message costs, per message (no torch).

One message at the paper's protocol shape, (1, 64, 64, 64) fp16 unless told
otherwise, with keys and a credential made in memory
(:mod:`stamp_deploy.runtime.trust`):

* ``sign``: :meth:`~stamp_deploy.runtime.trust.Identity.sign` of the encoded message (SHA-256 over it, one ECDSA signature);
* ``verify``: :meth:`~stamp_deploy.runtime.trust.GroupTrust.authenticate` of the signed message with its sender's
  credential already verified (a steady sender): envelope, validity, revocation and one ECDSA verification (SHA-256
  over the message), what authentication adds on the receiving side;
* ``first_verify``: the same for a credential not seen before (a new
  verifier each time): the authority's signature is verified too;
* ``accept``: :meth:`~stamp_deploy.runtime.trust.GroupTrust.accept`, everything a receiver does before the revert:
  ``verify``, the decode of the message, its header against the credential, freshness and the replay cache;
* ``decode``: the plain decode of the unsigned message, for comparison;
* ``bytes_added``: what the signed envelope adds (credential and signature);
* ``guard``: the guard's decision per message of a frame of :data:`GUARD_FRAME` messages from senders of as many
  models (:meth:`~stamp_deploy.runtime.guard.Guard.decide` after each message's view), each warped by a header pose a
  few metres and degrees off the ego's: plausibility, consensus with the ego's own protocol feature, witnesses and
  registration, before the revert, to set beside the reverter's time of ``stamp bench frame``.

Times are medians over ``runs`` (``first_runs`` for ``first_verify``), in
milliseconds, on the CPU named in the report.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
from cryptography.hazmat.primitives.asymmetric import ec

from ..results import machine_summary
from ..spec import FeatureSpec
from .guard import Guard, message_theta, open_profile
from .message import Message, decode, encode
from .trust import GroupTrust, Identity, issue_credential

__all__ = ["PAPER_MESSAGE", "trust_bench"]

PAPER_MESSAGE = (1, 64, 64, 64)  # the paper's protocol feature map on the wire
BENCH_MODEL = "agent1-lidar-voxel-attn-det"  # a zoo agent's ref: the credential's model, as long as the zoo's names
TARGETS = {"sign_ms": 1.0, "verify_ms": 1.0, "bytes_added": 300}
GUARD_FRAME = 3  # messages of a frame the guard's time is measured on (each from another model: every test runs)


def _guard_ms(feature: np.ndarray, runs: int, frame: int = GUARD_FRAME) -> float:
    """Median ms per message of the guard's decision on a frame of ``frame`` messages of as many models (each the
    others' witness), every test run (a profile that accepts everything): their views, then :meth:`Guard.decide`."""
    rng = np.random.default_rng(1)
    own = feature.astype(np.float32) + rng.standard_normal(feature.shape, dtype=np.float32)
    c, h, w = feature.shape
    spec = FeatureSpec(c, h, w, -0.2 * h, -0.2 * w, 0.2 * h, 0.2 * w)
    thetas = [message_theta([3.0 + i, 1.0 - i, 0, 0, 7.0 * (i + 1), 0], [0.0] * 6, spec) for i in range(frame)]
    models = [f"model-{i}" for i in range(frame)]
    guard = Guard(open_profile(c, models))
    judge = lambda i: guard.decide([guard.view(feature, t, m) for t, m in zip(thetas, models)], own)  # noqa: E731
    return _median_ms(judge, runs) / frame


def _median_ms(fn: Callable[[int], object], runs: int) -> float:
    times = []
    for i in range(runs):
        t = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def trust_bench(
    runs: int = 200, first_runs: int = 50, shape: tuple[int, ...] = PAPER_MESSAGE, dtype: str = "float16"
) -> dict:
    """Median sign and verify times and the bytes added for one message of ``shape`` and ``dtype``."""
    if runs < 1 or first_runs < 1:
        raise ValueError(f"runs and first_runs must be >= 1, got {runs} and {first_runs}")
    authority, member = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    t0 = time.time()
    group, sender, protocol = "protocol", "cav-7", ("stamp-sim", "1.0")
    credential = issue_credential(
        authority, member.public_key(), sender, group, *protocol, t0 - 60, t0 + 86400, model=BENCH_MODEL
    )
    identity = Identity(member, credential)
    feature = np.random.default_rng(0).standard_normal(shape).astype(dtype)

    def wire(i: int) -> bytes:  # one message per run: distinct timestamps, so none is a replay
        return encode(Message(*protocol, group, sender, t0 + i * 1e-3, (1.0, 2.0, 0.0, 0.0, 90.0, 0.0), feature))

    wires = [wire(i) for i in range(max(runs, first_runs))]
    signed = [identity.sign(w) for w in wires]
    trust = GroupTrust()
    trust.trust(group, authority.public_key())
    trust.accept(identity.sign(wire(-1)), t0 - 1e-3)  # the credential is now verified and cached

    def first(i: int) -> None:
        fresh = GroupTrust()
        fresh.trust(group, authority.public_key())
        t = time.perf_counter()
        fresh.authenticate(signed[i], t0 + i * 1e-3)
        first_times.append(time.perf_counter() - t)

    first_times: list[float] = []
    for i in range(first_runs):
        first(i)
    result = {
        "shape": list(shape),
        "dtype": dtype,
        "message_bytes": len(wires[0]),
        "signed_bytes": len(signed[0]),
        "bytes_added": len(signed[0]) - len(wires[0]),
        "credential_bytes": len(credential),
        "runs": runs,
        "first_runs": first_runs,
        "guard_frame": GUARD_FRAME,
        "ms": {
            "sign": _median_ms(lambda i: identity.sign(wires[i]), runs),
            "verify": _median_ms(lambda i: trust.authenticate(signed[i], t0 + i * 1e-3), runs),
            "first_verify": float(np.median(first_times) * 1e3),
            "accept": _median_ms(lambda i: trust.accept(signed[i], t0 + i * 1e-3), runs),
            "decode": _median_ms(lambda i: decode(wires[i]), runs),
            "guard": _guard_ms(feature[0], max(10, runs // 10)),
        },
        "cpu": machine_summary(),
    }
    ms = result["ms"]
    result["ms"] = {k: round(v, 4) for k, v in ms.items()}
    result["targets"] = {
        "sign_ms": {
            "target": TARGETS["sign_ms"],
            "measured": result["ms"]["sign"],
            "met": ms["sign"] < TARGETS["sign_ms"],
        },
        "verify_ms": {
            "target": TARGETS["verify_ms"],
            "measured": result["ms"]["verify"],
            "met": ms["verify"] < TARGETS["verify_ms"],
        },
        "bytes_added": {
            "target": TARGETS["bytes_added"],
            "measured": result["bytes_added"],
            "met": result["bytes_added"] < TARGETS["bytes_added"],
        },
    }
    return result
