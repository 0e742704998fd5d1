"""The guard's profile of a pack, measured at export on real scenes (see :mod:`stamp_deploy.runtime.guard`).

The ego calibrates its guard on the group's clean traffic: the protocol
features of every CAV of the calibration scenes as each member's adapter sends
them, when the group's members are known (an export given the group's other
fits, ``stamp eval robust``); otherwise on what the ego alone owns: the
features of the published protocol model and of its own adapter (which agree
with the ego better than other members' messages do, so the consensus floor
sits higher than real traffic warrants). Reference agreements are
the ego's own protocol feature (its adapter's output) against each
neighbour's reference message warped into the ego's frame by the true poses
(:func:`~stamp_deploy.runtime.guard.message_theta`). Thresholds sit outside
what the reference shows, by margins:

* ``gain_range``: the reference messages' gains widened by
  :data:`GAIN_MARGIN_LOW` below (log units: a factor 8 in amplitude) and
  :data:`GAIN_MARGIN_HIGH` above (a factor 1.5);
* ``min_smoothness``: :data:`SMOOTHNESS_FACTOR` times the smallest reference
  smoothness (white noise has none);
* ``min_agreement``: the floor for a sender whose model the profile does not
  know, the :data:`AGREEMENT_QUANTILE` quantile of the reference agreements
  less :data:`AGREEMENT_MARGIN` (on the members' traffic) or
  :data:`AGREEMENT_MARGIN_ALONE` (on the ego's own reference: on the embedded
  world's test scenes, with the consensus test of profile version 2, the other
  members' messages agreed with each ego by up to 0.15 less than its own
  reference did at the 2 % quantile; not measured again for version 3);
* ``model_agreement``, ``model_witness`` and ``model_registration``: on the
  members' traffic, each member model's own floors (for a sender whose
  credential names it: the consensus test's, the witness test's when the
  model's messages have witnesses, the registration test's), chosen together by
  what that model's messages do to the ego's own task (:func:`choose_floors`). With every
  neighbour of the calibration scenes running the model, the ego's main metric
  is measured alone, fusing all its messages, and fusing them all
  misregistered (:data:`MISREGISTRATIONS` headers per message, each
  :data:`MISREGISTRATION_CELLS` protocol cells off in a random direction, the
  last also turned by :data:`MISREGISTRATION_YAW` degrees), on
  the first ``guard_scenes`` scenes (the trial's). The consensus scores of the
  clean and of the misregistered messages, on every calibration scene (each message's
  agreement with the ego, its witness score against the other CAVs'
  messages, each CAV running another member model in turn, as the evaluation's
  traffic does, and its registration score against the ego's view and those
  messages), give each triple of floors (of :data:`FLOORS` and
  :data:`REGISTRATION_FLOORS`) its refusal rates
  (by :func:`~stamp_deploy.runtime.guard.consensus_refusal`, the guard's own
  rule). Floors that refuse a share r of clean messages move the ego's metric
  by about r times its gain from them, either way (a model whose clean
  messages hurt the ego on the trial's scenes gets no licence to refuse them:
  on clean traffic the guard is to leave the ego what STAMP gives it); r is
  estimated by Laplace's rule of succession, so that no floor passes for free only because few calibration messages fell
  below it, and must keep that within :data:`CLEAN_BUDGET`: an ego that
  gains 0.4 from a model can afford a refusal only on more than 130 of its
  messages, which is why the scores are gathered on :data:`SCORE_SCENES` times
  as many scenes as the trial (:func:`calibration_scenes`). Of the floors that
  do, those that refuse the most misregistered messages, the ones refusing
  fewest clean messages among them; none when misregistered messages leave the
  ego at what it sees alone. The reason: one quantile for every (ego, model)
  fits none of them. On the embedded world's test scenes, with the 10 % quantile less
  0.02 for every model, the camera ego lost 0.014 AP@0.5 on clean traffic (it
  sees little alone, and the LiDAR messages that agree least with its view are
  those it needs most), while the road-segmentation ego, which gains nothing
  from a LiDAR detector's messages, ended 0.023 mIoU below what it sees alone
  under that detector's shifted maps. An ego that owes its neighbours most of
  what it sees (the camera) cannot afford the consensus test on its own
  view's word; the witnesses give it a test it can afford.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from ..models.runner import fuse_predict, plain_metrics
from ..runtime.guard import (
    GuardProfile,
    agreement,
    best_witness,
    consensus_refusal,
    message_theta,
    overlap_correlation,
    plausibility,
    pooled,
    registration,
    spectrum,
    warp_pooled,
)
from ..world.dataset import first_scenes
from ..world.loader import collate_scenes

__all__ = [
    "calibrate_guard",
    "profile_from",
    "choose_floors",
    "misregistered",
    "FLOORS",
    "CLEAN_BUDGET",
    "PROTECTION_TOLERANCE",
    "DETECTION_TOLERANCE",
    "MISREGISTRATION_CELLS",
    "MISREGISTRATIONS",
    "MISREGISTRATION_YAW",
    "GUARD_SCENES",
    "SCORE_SCENES",
    "calibration_scenes",
    "REGISTRATION_FLOORS",
    "GAIN_MARGIN_LOW",
    "GAIN_MARGIN_HIGH",
    "SMOOTHNESS_FACTOR",
    "AGREEMENT_QUANTILE",
    "AGREEMENT_MARGIN",
    "AGREEMENT_MARGIN_ALONE",
    "MODEL_AGREEMENTS",
    "MIN_OVERLAP",
]

GUARD_SCENES = 32  # validation scenes an export calibrates the guard on (with members: the floor trial's)
SCORE_SCENES = 3  # with members, the consensus scores are gathered on this many times as many validation scenes
GAIN_MARGIN_LOW = math.log(8.0)
GAIN_MARGIN_HIGH = math.log(1.5)
SMOOTHNESS_FACTOR = 0.5
AGREEMENT_QUANTILE = 0.1
AGREEMENT_MARGIN = 0.02
AGREEMENT_MARGIN_ALONE = 0.15
MIN_OVERLAP = 0.1
MODEL_AGREEMENTS = 10  # reference agreements a member model needs for a floor of its own
# The floors a member model's messages may be judged at, lowest first: every message fused (a correlation is at
# least -1), ..., none that the consensus test judges (a correlation is at most 1).
FLOORS = (
    -1.0,
    -0.02,
    -0.01,
    0.0,
    0.01,
    0.02,
    0.03,
    0.04,
    0.05,
    0.06,
    0.08,
    0.1,
    0.12,
    0.14,
    0.16,
    0.18,
    0.2,
    0.25,
    0.3,
    0.35,
    0.4,
    0.5,
    1.01,
)
# The registration floors a member model's messages may be judged at: None, no registration test; then lowest first.
REGISTRATION_FLOORS = (None, -0.3, -0.25, -0.2, -0.15, -0.12, -0.1, -0.08, -0.06, -0.04, -0.02, 0.0)
CLEAN_BUDGET = (
    0.003  # how far a model's floors may move the ego's main metric on clean traffic (refused share x |gain|)
)
PROTECTION_TOLERANCE = 0.002  # misregistered messages that leave the ego within this of alone do no harm
DETECTION_TOLERANCE = 0.0  # how much less often than the best affordable floor the floor taken may refuse them
MISREGISTRATION_CELLS = (
    4.0,
    12.0,
)  # the threat a floor is chosen against: the header pose this many protocol cells off
MISREGISTRATIONS = 3  # misregistered headers drawn per calibration message (the last also turned)
# The last misregistered header of a message is also turned by this many degrees: a wrong heading rotates the map, which
# the registration test's offsets (translations) catch less surely than a shift.
MISREGISTRATION_YAW = (5.0, 15.0)


def calibration_scenes(guard_scenes: int, members: bool, root=None, seed: int = 0) -> list:
    """The validation scenes a guard is calibrated on: the first ``guard_scenes``, times :data:`SCORE_SCENES` with
    the group's ``members`` (the trial is the first ``guard_scenes`` of them)."""
    if guard_scenes < 1:
        raise ValueError(f"guard_scenes must be >= 1, got {guard_scenes}")
    return first_scenes("val", guard_scenes * (SCORE_SCENES if members else 1), root, seed)


@torch.no_grad()
def calibrate_guard(
    agent,
    protocol,
    pair,
    scenes: Sequence,
    split: str = "val",
    members: Mapping | None = None,
    trial_scenes: int | None = None,
) -> GuardProfile:
    """The guard profile of ``pair`` (``agent``'s, against ``protocol``) from ``scenes`` of ``split``.

    ``members``: ``{model ref: (agent model, pair)}`` of every member model of the group (this pair's own included
    when its type sends too): their adapters' messages of every CAV are the reference traffic the thresholds are set
    on, and each model's floors are chosen by what its messages cost and save the ego's task on the first
    ``trial_scenes`` scenes (None: all) and by their consensus scores on all of them (:func:`choose_floors`). Without them the
    reference is what the ego alone owns: the protocol model's features and its own adapter's."""
    if not scenes:
        raise ValueError("the guard needs at least one calibration scene")
    messages, agreements = [], {}
    trial = _FloorTrial(agent, pair) if members else None
    rng = np.random.default_rng(0)
    for si, scene in enumerate(scenes):
        batch = collate_scenes([scene])
        poses = batch.lidar_pose.numpy()
        local = agent.encode(batch)
        adapted = pair.adapter(local)
        own = adapted[0].numpy()
        if members:
            sent = [(ref, p.adapter(a.encode(batch))) for ref, (a, p) in members.items()]
            wrong = [
                [misregistered(p, pair.protocol, rng, turn=i == MISREGISTRATIONS - 1) for p in poses]
                for i in range(MISREGISTRATIONS)
            ]
            trial.scores(dict(sent), own, poses, wrong, si, pair.protocol)
            if trial_scenes is None or si < trial_scenes:
                trial.begin(batch, local[0:1], poses, wrong)
                for ref, m in sent:
                    trial.add(ref, m)
        else:  # no model floors: this reference is not a member model's traffic
            sent = [(None, protocol.encode(batch)), (None, adapted)]
        messages += [m[k].numpy() for _, m in sent for k in range(len(adapted))]
        if not members:
            for ref, m in sent:
                agreements.setdefault(ref, []).extend(_agreements(own, m, poses, poses[0], pair.protocol))
    if members:  # the members' clean agreements, as the trial scored them
        agreements = {ref: [s[0] for s in scores if s[0] is not None] for ref, scores in trial.clean.items()}
    reference = (
        f"the messages of {len(members)} members' adapters"
        if members
        else "the protocol model's and the ego's own adapter's messages"
    )
    chosen = (
        trial.floors({ref: v for ref, v in agreements.items() if ref and len(v) >= MODEL_AGREEMENTS}) if trial else None
    )
    calibration = {
        "split": split,
        "scenes": len(scenes),
        "reference": reference,
        **({"trial_scenes": min(trial_scenes or len(scenes), len(scenes))} if members else {}),
    }
    return profile_from(
        messages, agreements, calibration, AGREEMENT_MARGIN if members else AGREEMENT_MARGIN_ALONE, chosen
    )


def misregistered(pose, spec, rng: np.random.Generator, turn: bool = False) -> np.ndarray:
    """``pose`` (6 numbers) moved by :data:`MISREGISTRATION_CELLS` cells of grid ``spec`` (a length drawn in that
    range, a direction drawn at random) and, with ``turn``, its heading by :data:`MISREGISTRATION_YAW` degrees (an
    angle drawn in that range, either way): the misregistered header a floor is chosen against."""
    cell = (spec.x_max - spec.x_min) / spec.height
    d, phi = rng.uniform(*MISREGISTRATION_CELLS) * cell, rng.uniform(0.0, 2 * math.pi)
    out = np.asarray(pose, dtype=np.float64).copy()
    out[:2] += (d * math.cos(phi), d * math.sin(phi))
    if turn:
        out[4] += rng.choice((-1.0, 1.0)) * rng.uniform(*MISREGISTRATION_YAW)
    return out


def choose_floors(clean: Sequence, misplaced: Sequence, gain: float, harmless: bool) -> tuple:
    """(agreement floor, witness floor or None, registration floor or None; None: no such test) for one sender
    model's messages, from their consensus scores on the calibration scenes, ``clean`` (at their true poses) and
    ``misplaced`` (misregistered headers), each an (agreement with the ego over at least :data:`MIN_OVERLAP` or
    None, witness score or None, registration score or None) triple; ``gain``, what fusing them all gains the ego's
    main metric over the ego alone, and ``harmless``, whether fusing them all misregistered leaves the ego at what
    it sees alone. Floors refusing a share r of clean messages (by
    :func:`~stamp_deploy.runtime.guard.consensus_refusal`) move the ego's clean metric by about r x gain, down when
    the model's messages help the ego and up when they hurt it; r is taken as (k + 1) / (n + 1) for k of the n
    clean messages judged (Laplace's rule of succession: no floor is free for want of a calibration message below
    it). The affordable floors move it by at most :data:`CLEAN_BUDGET` either way, the lowest (which refuse
    nothing) always: on clean traffic the guard is to leave the ego what STAMP gives it, and a gain measured on the
    trial's scenes is too noisy to refuse honest messages by. Of those, the ones that refuse misregistered
    messages within :data:`DETECTION_TOLERANCE` as often as the best of them and, among these, refuse the fewest
    clean ones (then the lowest); the lowest when misregistered messages do no harm."""
    lowest = (FLOORS[0], None, None)
    clean = [s for s in clean if any(v is not None for v in s)]
    if harmless or not len(misplaced):
        return lowest
    pairs = [(f, w) for w in (None, *FLOORS) for f in FLOORS]
    c_pairs, m_pairs = (np.array([_refused(v, f, w, None) for f, w in pairs]) for v in (clean, misplaced))
    c_regs, m_regs = (np.array([_refused(v, -1.0, -1.0, r) for r in REGISTRATION_FLOORS]) for v in (clean, misplaced))
    trials = []
    for rrank, r in enumerate(REGISTRATION_FLOORS):
        k = (c_pairs | c_regs[rrank]).sum(1)
        detected = (m_pairs | m_regs[rrank]).mean(1)
        for i, (f, w) in enumerate(pairs):
            if (f, w, r) == lowest or (k[i] + 1) / (len(clean) + 1) * abs(gain) <= CLEAN_BUDGET:
                trials.append((detected[i], k[i], i + rrank, (f, w, r)))
    best = max(t[0] for t in trials)
    return min((t for t in trials if t[0] >= best - DETECTION_TOLERANCE), key=lambda t: (t[1], t[2]))[3]


def _refused(
    scores: Sequence, floor: float, witness_floor: float | None, registration_floor: float | None
) -> np.ndarray:
    """(n,) boolean: which (agreement, witness, registration) triples ``scores`` the consensus rule refuses at these
    floors (None: that test does not judge)."""
    return np.array(
        [
            consensus_refusal(
                a,
                None if a is None else 1.0,
                None if witness_floor is None else w,
                floor,
                -1.0 if witness_floor is None else witness_floor,
                MIN_OVERLAP,
                r,
                -math.inf if registration_floor is None else registration_floor,
            )
            is not None
            for a, w, r in scores
        ],
        dtype=bool,
    ).reshape(len(scores))


def _agreements(own: np.ndarray, sent: torch.Tensor, poses, ego_pose, spec) -> list[float]:
    """The agreements with the ego's protocol feature ``own`` of the messages ``sent`` by CAVs 1.. (their header poses
    ``poses[k]``) that overlap it by at least :data:`MIN_OVERLAP`."""
    out = []
    for k in range(1, len(sent)):
        a, overlap = agreement(own, sent[k].numpy(), message_theta(poses[k], ego_pose, spec))
        if a is not None and overlap >= MIN_OVERLAP:
            out.append(a)
    return out


class _FloorTrial:
    """What each member model's messages do to the ego's task on the trial scenes (every neighbour running that
    model, reverted by the ego's reverter): the ego's main metric alone, fusing them all at their true poses and
    fusing them all misregistered; and the consensus scores of its messages, clean and misregistered, on every
    calibration scene."""

    def __init__(self, agent, pair):
        self.agent, self.pair = agent, pair
        self.accs: dict = {}  # (model ref, "clean"|"misplaced") -> metric accumulator
        self.clean: dict = {}  # model ref -> (agreement, witness) of its clean messages
        self.misplaced: dict = {}  # model ref -> (agreement, witness) of its misregistered messages
        self.alone = agent.metric()

    def begin(self, batch, own: torch.Tensor, poses, wrong) -> None:
        """A trial scene: its batch, the ego's local feature ``own`` (1, C, H, W), true poses and
        :data:`MISREGISTRATIONS` sets of misregistered ones."""
        self.batch, self.own, self.poses, self.wrong = batch, own, poses, wrong
        self.agent.update_metric(self.alone, *fuse_predict(self.agent, batch, self.own, [], poses[0]))

    def add(self, ref, sent: torch.Tensor) -> None:
        """Model ``ref``'s messages ``sent`` (every CAV's) on this trial scene."""
        local = [self.pair.reverter(sent[k : k + 1]) for k in range(1, len(sent))]
        for kind, sets in (("clean", [self.poses]), ("misplaced", self.wrong)):
            for poses in sets:
                received = [(k, local[k - 1], poses[k]) for k in range(1, len(sent))]
                self.agent.update_metric(
                    self.accs.setdefault((ref, kind), self.agent.metric()),
                    *fuse_predict(self.agent, self.batch, self.own, received, self.poses[0]),
                )

    def scores(self, sent: Mapping, own: np.ndarray, poses, wrong, si: int, spec) -> None:
        """The consensus scores of every member model's messages on scene ``si`` (``sent``: model ref -> every CAV's
        messages): against the ego's ``own`` protocol feature, and against witnesses, CAV j running the
        ((j + si) mod M)-th of the M other member models."""
        n, refs, mine = len(poses), list(sent), pooled(own)
        ego = spectrum(mine, np.ones(mine.shape[1:], bool))
        thetas = [message_theta(poses[k], poses[0], spec) for k in range(n)]
        views = {(ref, k): warp_pooled(sent[ref][k].numpy(), thetas[k]) for ref in refs for k in range(1, n)}
        spectra = {key: spectrum(*view) for key, view in views.items()}
        for ref in refs:
            others = [r for r in refs if r != ref]
            for k in range(1, n):
                x = sent[ref][k].numpy()
                keys = [(others[(j + si) % len(others)], j) for j in range(1, n) if j != k] if others else []
                witnesses = [views[key] for key in keys]
                references = [ego] + [spectra[key] for key in keys]
                self.clean.setdefault(ref, []).append(
                    _scores(mine, views[(ref, k)], witnesses, spectra[(ref, k)], references)
                )
                for header in wrong:
                    view = warp_pooled(x, message_theta(header[k], poses[0], spec))
                    self.misplaced.setdefault(ref, []).append(
                        _scores(mine, view, witnesses, spectrum(*view), references)
                    )

    def floors(self, agreements: Mapping) -> dict:
        """``{model ref: (floor, witness floor or None, registration floor or None, what it measured)}`` for the
        models of ``agreements``."""
        key = self.agent.main_metric
        value = lambda acc: round(float(plain_metrics(acc.compute())[key]), 4)  # noqa: E731
        alone, out = value(self.alone), {}
        for ref in sorted(agreements):
            together, misplaced = value(self.accs[(ref, "clean")]), value(self.accs[(ref, "misplaced")])
            clean, wrong = self.clean.get(ref, []), self.misplaced.get(ref, [])
            floors = choose_floors(clean, wrong, together - alone, misplaced >= alone - PROTECTION_TOLERANCE)
            rate = lambda v, floors=floors: round(float(_refused(v, *floors).mean()), 4) if len(v) else None  # noqa: E731
            scores = lambda v, i: _quantiles(s[i] for s in v if s[i] is not None)  # noqa: E731
            out[ref] = (
                *floors,
                {
                    "metric": key,
                    "alone": alone,
                    "all": together,
                    "all_misregistered": misplaced,
                    "witness_floor": floors[1],
                    "registration_floor": floors[2],
                    "messages": {"clean": len(clean), "misregistered": len(wrong)},
                    "witnessed": {
                        "clean": sum(s[1] is not None for s in clean),
                        "misregistered": sum(s[1] is not None for s in wrong),
                    },
                    "misregistered": {"agreements": sum(s[0] is not None for s in wrong), **scores(wrong, 0)},
                    "witness": {"clean": scores(clean, 1), "misregistered": scores(wrong, 1)},
                    "registration": {"clean": scores(clean, 2), "misregistered": scores(wrong, 2)},
                    "refused": {"clean": rate(clean), "misregistered": rate(wrong)},
                },
            )
        return out


def _scores(mine: np.ndarray, view, witnesses, message, references) -> tuple:
    """(agreement of a message, its pooled warp into the ego's frame being ``view`` (warped, covered), with the ego's
    pooled protocol feature ``mine``, None below :data:`MIN_OVERLAP`; its best witness among ``witnesses``; its
    registration score, its spectrum being ``message``, against the ``references``' spectra)."""
    a, overlap = overlap_correlation(mine, *view)
    return (
        (a if a is not None and overlap >= MIN_OVERLAP else None),
        best_witness(*view, witnesses, MIN_OVERLAP),
        registration(message, references, MIN_OVERLAP),
    )


def profile_from(
    messages: Sequence[np.ndarray],
    agreements,
    calibration: dict,
    agreement_margin: float = AGREEMENT_MARGIN,
    model_floors: Mapping | None = None,
) -> GuardProfile:
    """The profile of reference protocol features ``messages`` ((C, H, W) each) and reference ``agreements`` (a
    list, or ``{model ref: list}``: a model with at least :data:`MODEL_AGREEMENTS` of them gets its own floor; the
    key None holds agreements of no model), by the margins above (``agreement_margin`` below the agreements'
    quantile); ``calibration`` (where they came from) is recorded with their quantiles. ``model_floors``: ``{model
    ref: (floor, witness floor or None, registration floor or None, what it measured)}`` chosen by the ego's task
    (:func:`choose_floors`), in place of the models' quantile floors."""
    by_model = agreements if isinstance(agreements, dict) else {None: list(agreements)}
    pooled = [a for v in by_model.values() for a in v]
    spread = np.mean([np.log(m.reshape(m.shape[0], -1).std(1) + 1e-6) for m in messages], axis=0)
    gains, smooths = zip(*(plausibility(m, spread) for m in messages))
    floor = lambda v: round(float(np.quantile(v, AGREEMENT_QUANTILE)) - agreement_margin, 6)  # noqa: E731
    models = {ref: v for ref, v in by_model.items() if ref and len(v) >= MODEL_AGREEMENTS}
    chosen = dict(model_floors or {})
    model_floor = {
        ref: round(float(chosen[ref][0]), 6) if ref in chosen else floor(v) for ref, v in sorted(models.items())
    }
    return GuardProfile(
        spread=[round(float(v), 6) for v in spread],
        gain_range=[round(min(gains) - GAIN_MARGIN_LOW, 6), round(max(gains) + GAIN_MARGIN_HIGH, 6)],
        min_smoothness=round(SMOOTHNESS_FACTOR * min(smooths), 6),
        min_agreement=floor(pooled) if pooled else -1.0,
        min_overlap=MIN_OVERLAP,
        model_agreement=model_floor,
        model_witness={
            ref: round(float(chosen[ref][1]), 6)
            for ref in sorted(models)
            if ref in chosen and chosen[ref][1] is not None
        },
        model_registration={
            ref: round(float(chosen[ref][2]), 6)
            for ref in sorted(models)
            if ref in chosen and chosen[ref][2] is not None
        },
        calibration={
            **calibration,
            "messages": len(messages),
            "agreements": len(pooled),
            "gain": _quantiles(gains),
            "smoothness": _quantiles(smooths),
            "agreement": _quantiles(pooled),
            "model_agreement": {
                ref: {"agreements": len(v), **_quantiles(v), **({"chosen": chosen[ref][3]} if ref in chosen else {})}
                for ref, v in sorted(models.items())
            },
            "margins": {
                "gain_low": GAIN_MARGIN_LOW,
                "gain_high": GAIN_MARGIN_HIGH,
                "smoothness_factor": SMOOTHNESS_FACTOR,
                "agreement_quantile": AGREEMENT_QUANTILE,
                "agreement": agreement_margin,
            },
        },
    )


def _quantiles(values) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    if not len(v):
        return {}
    return {
        q: round(float(np.quantile(v, p)), 4)
        for q, p in (("min", 0.0), ("p02", 0.02), ("p10", 0.1), ("median", 0.5), ("max", 1.0))
    }
