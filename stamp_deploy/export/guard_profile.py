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
* ``min_agreement``: the :data:`AGREEMENT_QUANTILE` quantile of the reference
  agreements less :data:`AGREEMENT_MARGIN` (on the members' traffic; and in
  ``model_agreement`` the same of each member model's own messages, the floor
  for a sender whose credential names that model) or
  :data:`AGREEMENT_MARGIN_ALONE` (on the ego's own reference: on the embedded
  world's test scenes, with the consensus test of profile version 2, the other
  members' messages agreed with each ego by up to 0.15 less than its own
  reference did at the 2 % quantile; not measured again for version 3). The 10 %
  quantile, not a rarer one: a clean message that agrees so little with the
  ego's own view adds little to its fusion (in ``stamp eval robust`` on the
  embedded world, refusing the quarter of clean messages that agreed least
  moved no ego's metric down by more than 0.004), while misregistered and
  replayed maps sit in that tail.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from ..runtime.guard import GuardProfile, agreement, message_theta, plausibility
from ..world.loader import collate_scenes

__all__ = ["calibrate_guard", "profile_from", "GUARD_SCENES", "GAIN_MARGIN_LOW", "GAIN_MARGIN_HIGH", "SMOOTHNESS_FACTOR",
           "AGREEMENT_QUANTILE", "AGREEMENT_MARGIN", "AGREEMENT_MARGIN_ALONE", "MODEL_AGREEMENTS", "MIN_OVERLAP"]

GUARD_SCENES = 16  # validation scenes an export calibrates the guard on
GAIN_MARGIN_LOW = math.log(8.0)
GAIN_MARGIN_HIGH = math.log(1.5)
SMOOTHNESS_FACTOR = 0.5
AGREEMENT_QUANTILE = 0.1
AGREEMENT_MARGIN = 0.02
AGREEMENT_MARGIN_ALONE = 0.15
MIN_OVERLAP = 0.1
MODEL_AGREEMENTS = 10  # reference agreements a member model needs for a floor of its own


@torch.no_grad()
def calibrate_guard(agent, protocol, pair, scenes: Sequence, split: str = "val", members: Mapping | None = None) -> GuardProfile:
    """The guard profile of ``pair`` (``agent``'s, against ``protocol``) from ``scenes`` of ``split``.

    ``members``: ``{model ref: (agent model, pair)}`` of every member model of the group (this pair's own included
    when its type sends too): their adapters' messages of every CAV are the reference traffic the thresholds are set
    on, and each model's own agreements give it its own floor. Without them the reference is what the ego alone
    owns: the protocol model's features and its own adapter's."""
    if not scenes:
        raise ValueError("the guard needs at least one calibration scene")
    messages, agreements = [], {}
    for scene in scenes:
        batch = collate_scenes([scene])
        poses = batch.lidar_pose.numpy()
        adapted = pair.adapter(agent.encode(batch))
        own = adapted[0].numpy()
        if members:
            sent = [(ref, p.adapter(a.encode(batch))) for ref, (a, p) in members.items()]
        else:  # no model floors: this reference is not a member model's traffic
            sent = [(None, protocol.encode(batch)), (None, adapted)]
        messages += [m[k].numpy() for _, m in sent for k in range(len(adapted))]
        for k in range(1, len(adapted)):
            theta = message_theta(poses[k], poses[0], pair.protocol)
            for ref, m in sent:
                a, overlap = agreement(own, m[k].numpy(), theta)
                if a is not None and overlap >= MIN_OVERLAP:
                    agreements.setdefault(ref, []).append(a)
    reference = f"the messages of {len(members)} members' adapters" if members else "the protocol model's and the ego's own adapter's messages"
    return profile_from(messages, agreements, {"split": split, "scenes": len(scenes), "reference": reference},
                        AGREEMENT_MARGIN if members else AGREEMENT_MARGIN_ALONE)


def profile_from(messages: Sequence[np.ndarray], agreements, calibration: dict,
                 agreement_margin: float = AGREEMENT_MARGIN) -> GuardProfile:
    """The profile of reference protocol features ``messages`` ((C, H, W) each) and reference ``agreements`` (a
    list, or ``{model ref: list}``: a model with at least :data:`MODEL_AGREEMENTS` of them gets its own floor; the
    key None holds agreements of no model), by the margins above (``agreement_margin`` below the agreements'
    quantile); ``calibration`` (where they came from) is recorded with their quantiles."""
    by_model = agreements if isinstance(agreements, dict) else {None: list(agreements)}
    pooled = [a for v in by_model.values() for a in v]
    spread = np.mean([np.log(m.reshape(m.shape[0], -1).std(1) + 1e-6) for m in messages], axis=0)
    gains, smooths = zip(*(plausibility(m, spread) for m in messages))
    floor = lambda v: round(float(np.quantile(v, AGREEMENT_QUANTILE)) - agreement_margin, 6)  # noqa: E731
    models = {ref: v for ref, v in by_model.items() if ref and len(v) >= MODEL_AGREEMENTS}
    return GuardProfile(
        spread=[round(float(v), 6) for v in spread],
        gain_range=[round(min(gains) - GAIN_MARGIN_LOW, 6), round(max(gains) + GAIN_MARGIN_HIGH, 6)],
        min_smoothness=round(SMOOTHNESS_FACTOR * min(smooths), 6),
        min_agreement=floor(pooled) if pooled else -1.0,
        min_overlap=MIN_OVERLAP,
        model_agreement={ref: floor(v) for ref, v in sorted(models.items())},
        calibration={**calibration, "messages": len(messages), "agreements": len(pooled),
                     "gain": _quantiles(gains), "smoothness": _quantiles(smooths), "agreement": _quantiles(pooled),
                     "model_agreement": {ref: {"agreements": len(v), **_quantiles(v)} for ref, v in sorted(models.items())},
                     "margins": {"gain_low": GAIN_MARGIN_LOW, "gain_high": GAIN_MARGIN_HIGH, "smoothness_factor": SMOOTHNESS_FACTOR,
                                 "agreement_quantile": AGREEMENT_QUANTILE, "agreement": agreement_margin}},
    )


def _quantiles(values) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    if not len(v):
        return {}
    return {q: round(float(np.quantile(v, p)), 4) for q, p in (("min", 0.0), ("p02", 0.02), ("p10", 0.1), ("median", 0.5), ("max", 1.0))}
