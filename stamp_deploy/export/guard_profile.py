"""The guard's profile of a pack, measured at export on clean validation traffic (see :mod:`stamp_deploy.runtime.guard`).

A guard is calibrated on what a group sends when nothing is wrong, and on
nothing else: no fault, attack or trial of what refusing pays takes part, so no
threat family informs a threshold and every fault the evaluation tries is one
the calibration never saw (``stamp eval robust`` measures how the guard does
against each family: docs/results.md, section robust). The reference traffic
is the protocol features every member's adapter sends for every CAV of the
first ``guard_scenes`` validation scenes (:func:`calibrate_group`; a pack
exported without its group's fits has only its own adapter as member). From it:

* the **plausibility model**, one for the whole group (a message that is not a
  protocol feature is refused by every ego): the per-channel statistics of
  every message of the even-numbered scenes give the standardisation and the
  :data:`PLAUSIBILITY_COMPONENTS` principal components of the whitening; the
  ceiling of the atypicality is the :data:`ATYPICALITY_QUANTILE` quantile of
  the odd-numbered scenes' messages (held out, so the ceiling is not that of
  the very messages the whitening was fitted to) times
  :data:`ATYPICALITY_MARGIN`; the smoothness floor
  :data:`SMOOTHNESS_FACTOR` times the lowest smoothness seen;
* the **basis** of the consistency tests: the :data:`BASIS_CHANNELS` principal
  directions of the pooled maps' channels (each map's cells about their mean);
* the **floors**, for each ego and each sender model: every ego (CAV 0 of a
  scene running its model) receives its scene's other CAVs as frames in which
  the CAVs run the member models in every rotation, header poses exact in half
  of the rotations and with the pose noise :data:`POSE_NOISE` (the
  localisation error a group is expected to live with) in the other half; the
  guard's own :meth:`~stamp_deploy.runtime.guard.Guard.scores` score every
  message, and each test's floor for a model is the :data:`FLOOR_QUANTILE`
  quantile of that model's clean scores less a margin
  (:data:`FLOOR_MARGIN`, :data:`TEXTURE_MARGIN`), over all models together for
  a model with fewer than :data:`MIN_SCORES` of them and for models the
  profile does not know. Three consistency tests judge a message the ego sees
  (texture, registration, agreement; the witnesses only one it cannot), each
  at a 1 % quantile: together under the 3 % of clean messages a guard may
  refuse. (At the 0.5 % quantile less 0.02, a check on 8 training scenes of
  the embedded world refused no clean message of 76 and left most misregistered
  ones through: the budget was unspent.)

The members' encodings are the cost; they are computed once per group and
process (:func:`calibrate_group` remembers the last group), so exporting a
group's packs one after another encodes the scenes once.
"""

from __future__ import annotations

import math
import time
from typing import Mapping, Sequence

import numpy as np
import torch

from ..cfa.cache import model_digest
from ..geometry.pose import PoseNoise
from ..models.runner import noisy_poses
from ..runtime.guard import (
    PROFILE_VERSION,
    Floors,
    Guard,
    GuardProfile,
    Plausibility,
    Whitening,
    channel_statistics,
    message_theta,
    pooled,
)
from ..world.dataset import first_scenes
from ..world.loader import collate_scenes

__all__ = [
    "calibrate_guard",
    "calibrate_group",
    "calibration_scenes",
    "plausibility_model",
    "basis_of",
    "GUARD_SCENES",
    "BASIS_CHANNELS",
    "PLAUSIBILITY_COMPONENTS",
    "ATYPICALITY_QUANTILE",
    "ATYPICALITY_MARGIN",
    "SMOOTHNESS_FACTOR",
    "FLOOR_QUANTILE",
    "FLOOR_MARGIN",
    "TEXTURE_MARGIN",
    "MIN_SCORES",
    "POSE_NOISE",
    "MIN_OVERLAP",
]

GUARD_SCENES = 32  # validation scenes an export calibrates the guard on
BASIS_CHANNELS = 8
PLAUSIBILITY_COMPONENTS = 16
ATYPICALITY_QUANTILE = 0.995
ATYPICALITY_MARGIN = 1.5  # a factor on the held-out quantile
SMOOTHNESS_FACTOR = 0.5
FLOOR_QUANTILE = 0.01
FLOOR_MARGIN = 0.0  # below a correlation's quantile
TEXTURE_MARGIN = math.log(4.0)  # below the texture's quantile: a detail a quarter as strong
MIN_SCORES = 20  # a model's clean scores of a test needed for a floor of its own
POSE_NOISE = 0.4  # the header pose noise of half the calibration frames (sigma of PoseNoise)
MIN_OVERLAP = 0.1
_TESTS = ("agreement", "witness", "registration", "texture")
_LOWEST = {"agreement": -1.0, "witness": -1.0, "registration": -2.0, "texture": -30.0}  # below any score


def calibration_scenes(guard_scenes: int, root=None, seed: int = 0) -> list:
    """The validation scenes a guard is calibrated on: the first ``guard_scenes``."""
    if guard_scenes < 1:
        raise ValueError(f"guard_scenes must be >= 1, got {guard_scenes}")
    return first_scenes("val", guard_scenes, root, seed)


def calibrate_guard(ego: str, members: Mapping, scenes: Sequence, split: str = "val") -> GuardProfile:
    """The guard profile of the ego running model ``ego`` (a key of ``members``): :func:`calibrate_group`'s."""
    if ego not in members:
        raise ValueError(f"guard calibration: the ego {ego!r} is not a member ({', '.join(members)})")
    return calibrate_group(members, scenes, split)[ego]


_LAST: dict = {}  # the last group calibrated: {"key": ..., "profiles": ...}


@torch.no_grad()
def calibrate_group(members: Mapping, scenes: Sequence, split: str = "val") -> dict[str, GuardProfile]:
    """``{model ref: GuardProfile}``: the profile of an ego of every member model, from the clean traffic of
    ``members`` (``{model ref: (agent model, pair)}``, every model of the group that sends) on ``scenes`` of
    ``split`` (the module docstring says how)."""
    if not scenes:
        raise ValueError("the guard needs at least one calibration scene")
    if not members:
        raise ValueError("the guard needs at least one member model")
    key = (
        split,
        tuple(s.scene_id for s in scenes),
        tuple((ref, model_digest(p)) for ref, (_, p) in sorted(members.items())),
    )
    if _LAST.get("key") == key:
        return _LAST["profiles"]
    t0 = time.perf_counter()
    refs = sorted(members)
    traffic = [_scene_traffic(members, refs, scene) for scene in scenes]
    t_encode = time.perf_counter() - t0
    spec = members[refs[0]][1].protocol
    messages = [m for _, sent in traffic for r in refs for m in sent[r]]
    stats = [channel_statistics(m) for m in messages]
    per_scene = [len(refs) * len(sent[refs[0]]) for _, sent in traffic]
    scene_of = np.repeat(np.arange(len(traffic)), per_scene)
    plausibility = plausibility_model(np.stack([s for s, _ in stats]), scene_of % 2 == 0)
    basis = basis_of(messages)
    base = dict(
        version=PROFILE_VERSION,
        plausibility=plausibility,
        min_smoothness=round(SMOOTHNESS_FACTOR * min(s for _, s in stats), 6),
        basis=basis,
        min_overlap=MIN_OVERLAP,
    )
    probe = Guard(GuardProfile(**base, floors=Floors(**_LOWEST)))
    scores = _clean_scores(probe, traffic, refs, spec)
    seconds = round(time.perf_counter() - t0, 2)
    whiten = Whitening(plausibility)
    atypicality, smoothness = _quantiles(whiten(s) for s, _ in stats), _quantiles(s for _, s in stats)
    profiles = {}
    for ego in refs:
        floors, table = _floors(scores[ego], refs)
        profiles[ego] = GuardProfile(
            **base,
            floors=floors,
            model_floors=table,
            calibration={
                "split": split,
                "scenes": len(scenes),
                "members": refs,
                "messages": len(messages),
                "atypicality": atypicality,
                "smoothness": smoothness,
                "scores": {
                    ref: {t: {"n": len(v), **_quantiles(v)} for t, v in by_test.items()}
                    for ref, by_test in sorted(scores[ego].items())
                },
                "rules": {
                    "atypicality_quantile": ATYPICALITY_QUANTILE,
                    "atypicality_margin": ATYPICALITY_MARGIN,
                    "smoothness_factor": SMOOTHNESS_FACTOR,
                    "floor_quantile": FLOOR_QUANTILE,
                    "floor_margin": FLOOR_MARGIN,
                    "texture_margin": TEXTURE_MARGIN,
                    "pose_noise": POSE_NOISE,
                },
                "seconds": {"encode": round(t_encode, 2), "total": seconds},
            },
        )
    _LAST.update(key=key, profiles=profiles)
    return profiles


def _scene_traffic(members: Mapping, refs: Sequence[str], scene) -> tuple:
    """(the scene's batch, {model ref: every CAV's protocol feature as that model's adapter sends it, float16 as on
    the wire, (C, H, W) each})."""
    batch = collate_scenes([scene])
    sent = {}
    for ref in refs:
        agent, pair = members[ref]
        out = pair.adapter(agent.encode(batch)).numpy().astype(np.float16)
        sent[ref] = [out[k] for k in range(len(out))]
    return batch, sent


def plausibility_model(stats: np.ndarray, fit: np.ndarray) -> Plausibility:
    """The :class:`~stamp_deploy.runtime.guard.Plausibility` of clean messages' statistics ``stats`` (N, 2C): fitted
    on the rows ``fit`` (boolean), its ceiling from the others (all of them when none is left out)."""
    held = ~fit if (~fit).any() and fit.any() else np.ones(len(stats), bool)
    train = stats[fit] if fit.any() else stats
    center = train.mean(0)
    scale = np.maximum(train.std(0), 1e-3)
    z = (train - center) / scale
    values, vectors = np.linalg.eigh(np.cov(z, rowvar=False) if len(z) > 1 else np.eye(z.shape[1]))
    order = np.argsort(values)[::-1]
    r = min(PLAUSIBILITY_COMPONENTS, len(order) - 1)
    top, rest = order[:r], order[r:]
    variances = np.maximum(values[top], 1e-3)
    residual = max(float(np.mean(values[rest])), 1e-3)
    draft = Plausibility(
        center=_r(center),
        scale=_r(scale),
        components=[_r(vectors[:, i]) for i in top],
        variances=_r(variances),
        residual=round(residual, 8),
        max_atypicality=1.0,
    )
    whiten = Whitening(draft)
    ceiling = float(np.quantile([whiten(s) for s in stats[held]], ATYPICALITY_QUANTILE)) * ATYPICALITY_MARGIN
    return draft.model_copy(update={"max_atypicality": round(ceiling, 6)})


def basis_of(messages: Sequence[np.ndarray], k: int = BASIS_CHANNELS) -> list[list[float]]:
    """The ``k`` principal directions (rows) of the channels of the pooled ``messages``, each map's cells about
    their mean."""
    c = messages[0].shape[0]
    cov = np.zeros((c, c))
    for m in messages:
        p = pooled(m).reshape(c, -1).astype(np.float64)
        p -= p.mean(1, keepdims=True)
        cov += p @ p.T
    values, vectors = np.linalg.eigh(cov)
    top = np.argsort(values)[::-1][: min(k, c)]
    return [_r(vectors[:, i]) for i in top]


def _clean_scores(guard: Guard, traffic: Sequence, refs: Sequence[str], spec) -> dict:
    """``{ego model: {sender model: {test: [scores]}}}`` of the clean traffic, as the guard scores it: on each
    scene, the ego CAV 0 running its model, the other CAVs every rotation of the member models."""
    out = {ego: {ref: {t: [] for t in _TESTS} for ref in refs} for ego in refs}
    m = len(refs)
    for si, (batch, sent) in enumerate(traffic):
        n = len(sent[refs[0]])
        for r in range(m):
            noise = PoseNoise(POSE_NOISE if r % 2 else 0.0, seed=si * m + r)
            poses = noisy_poses(batch, noise)
            types = {k: refs[(k + r + si) % m] for k in range(1, n)}
            views = [  # what CAV 0 receives, whichever model it runs
                guard.view(sent[types[k]][k], message_theta(poses[k], poses[0], spec), types[k]) for k in range(1, n)
            ]
            for ego in refs:
                own = sent[ego][0].astype(np.float32)
                for k, s in zip(range(1, n), guard.scores(views, own)):
                    for t in _TESTS:
                        v = getattr(s, t)
                        if v is not None and math.isfinite(v):
                            out[ego][types[k]][t].append(v)
    return out


def _floors(scores: Mapping, refs: Sequence[str]) -> tuple[Floors, dict[str, Floors]]:
    """(the floors of an unknown model, {model: its floors}) from one ego's clean scores of each sender model."""

    def floor(values, test: str) -> float:
        if not values:
            return _LOWEST[test]
        margin = TEXTURE_MARGIN if test == "texture" else FLOOR_MARGIN
        return round(max(float(np.quantile(values, FLOOR_QUANTILE)) - margin, _LOWEST[test]), 6)

    pooled_scores = {t: [v for ref in refs for v in scores[ref][t]] for t in _TESTS}
    group = Floors(**{t: floor(pooled_scores[t], t) for t in _TESTS})
    table = {
        ref: Floors(
            **{t: floor(scores[ref][t], t) if len(scores[ref][t]) >= MIN_SCORES else getattr(group, t) for t in _TESTS}
        )
        for ref in refs
    }
    return group, table


def _r(values) -> list[float]:
    return [round(float(v), 8) for v in values]


def _quantiles(values) -> dict:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if not len(v):
        return {}
    return {
        q: round(float(np.quantile(v, p)), 4)
        for q, p in (("min", 0.0), ("p005", 0.005), ("p02", 0.02), ("median", 0.5), ("p995", 0.995), ("max", 1.0))
    }
