"""The guard's profile of a pack, measured at export on real scenes (see :mod:`stamp_deploy.runtime.guard`).

The ego calibrates its guard on the group's clean traffic: the protocol
features of every CAV of the calibration scenes as each member's adapter sends
them, when the group's members are known (an export given the group's other
fits, ``stamp eval robust``); otherwise on what the ego alone owns: the
features of the published protocol model and of its own adapter (which agree
with the ego better than other members' messages do, so the consensus floor
sits higher than real traffic warrants). Reference agreements are
the ego's own view through its pair (:func:`own_view`) against each
neighbour's reference message, reverted and warped into the ego's frame by the
true poses. Thresholds sit outside what the
reference shows, by margins:

* ``gain_range``: the reference messages' gains widened by
  :data:`GAIN_MARGIN_LOW` below (log units: a factor 8 in amplitude) and
  :data:`GAIN_MARGIN_HIGH` above (a factor 1.5);
* ``min_smoothness``: :data:`SMOOTHNESS_FACTOR` times the smallest reference
  smoothness (white noise has none);
* ``min_agreement``: the :data:`AGREEMENT_QUANTILE` quantile of the reference
  agreements less :data:`AGREEMENT_MARGIN` (on the members' traffic) or
  :data:`AGREEMENT_MARGIN_ALONE` (on the ego's own reference: on the embedded
  world's test scenes, the other members' messages agreed with each ego by up
  to 0.15 less than its own reference did at the 2 % quantile). The 10 %
  quantile, not a rarer one: a clean message that agrees so little with the
  ego's own view adds little to its fusion (in ``stamp eval robust`` on the
  embedded world, refusing the quarter of clean messages that agreed least
  moved no ego's metric down by more than 0.004), while misregistered and
  replayed maps sit in that tail.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from ..geometry.warp import warp_to_ego
from ..runtime.guard import GuardProfile, agreement, plausibility
from ..world.loader import collate_scenes

__all__ = ["calibrate_guard", "profile_from", "in_ego_frame", "own_view", "GUARD_SCENES", "GAIN_MARGIN_LOW", "GAIN_MARGIN_HIGH", "SMOOTHNESS_FACTOR", "AGREEMENT_QUANTILE", "AGREEMENT_MARGIN", "AGREEMENT_MARGIN_ALONE",
           "MIN_OVERLAP"]

GUARD_SCENES = 16  # validation scenes an export calibrates the guard on
GAIN_MARGIN_LOW = math.log(8.0)
GAIN_MARGIN_HIGH = math.log(1.5)
SMOOTHNESS_FACTOR = 0.5
AGREEMENT_QUANTILE = 0.1
AGREEMENT_MARGIN = 0.02
AGREEMENT_MARGIN_ALONE = 0.15
MIN_OVERLAP = 0.1


def in_ego_frame(own: torch.Tensor, local: torch.Tensor, poses: np.ndarray, spec) -> np.ndarray:
    """A neighbour's reverted map ``local`` (1, C, H, W) warped into the frame of the ego at ``poses[0]`` (sent from
    ``poses[1]``), as the ego's fusion warps it: what the guard's consensus test compares with ``own``."""
    return warp_to_ego(torch.cat([own, local]), poses, 0, spec)[1].numpy()


def own_view(pair, own_protocol: torch.Tensor) -> torch.Tensor:
    """The ego's own view through its pair: its own protocol feature ``own_protocol`` (1, C', H', W', its adapter's
    output, as it broadcasts it) reverted, what the guard's consensus test compares a neighbour's reverted map with."""
    return pair.reverter(own_protocol)


@torch.no_grad()
def calibrate_guard(agent, protocol, pair, scenes: Sequence, split: str = "val", members: Sequence = ()) -> GuardProfile:
    """The guard profile of ``pair`` (``agent``'s, against ``protocol``) from ``scenes`` of ``split``.

    ``members``: ``(agent model, pair)`` of every member of the group (this pair's own included when its type
    sends too): their adapters' messages of every CAV are the reference traffic the thresholds are set on. Without
    them the reference is what the ego alone owns: the protocol model's features and its own adapter's."""
    if not scenes:
        raise ValueError("the guard needs at least one calibration scene")
    messages, agreements = [], []
    for scene in scenes:
        batch = collate_scenes([scene])
        poses = batch.lidar_pose.numpy()
        local = agent.encode(batch)
        adapted = pair.adapter(local)
        view = own_view(pair, adapted[0:1])[0].numpy()
        if members:
            sent = [p.adapter(a.encode(batch)) for a, p in members]
        else:
            sent = [protocol.encode(batch), adapted]
        messages += [m[k].numpy() for m in sent for k in range(len(local))]
        for k in range(1, len(local)):
            for m in sent:
                warped = in_ego_frame(local[0:1], pair.reverter(m[k : k + 1]), poses[[0, k]], agent.feature_spec)
                a, overlap = agreement(view, warped)
                if a is not None and overlap >= MIN_OVERLAP:
                    agreements.append(a)
    reference = f"the messages of {len(members)} members' adapters" if members else "the protocol model's and the ego's own adapter's messages"
    return profile_from(messages, agreements, {"split": split, "scenes": len(scenes), "reference": reference},
                        AGREEMENT_MARGIN if members else AGREEMENT_MARGIN_ALONE)


def profile_from(messages: Sequence[np.ndarray], agreements: Sequence[float], calibration: dict,
                 agreement_margin: float = AGREEMENT_MARGIN) -> GuardProfile:
    """The profile of reference protocol features ``messages`` ((C, H, W) each) and reference ``agreements``, by the
    margins above (``agreement_margin`` below the agreements' quantile); ``calibration`` (where they came from) is
    recorded with their quantiles."""
    spread = np.mean([np.log(m.reshape(m.shape[0], -1).std(1) + 1e-6) for m in messages], axis=0)
    gains, smooths = zip(*(plausibility(m, spread) for m in messages))
    floor = float(np.quantile(agreements, AGREEMENT_QUANTILE)) - agreement_margin if agreements else -1.0
    return GuardProfile(
        spread=[round(float(v), 6) for v in spread],
        gain_range=[round(min(gains) - GAIN_MARGIN_LOW, 6), round(max(gains) + GAIN_MARGIN_HIGH, 6)],
        min_smoothness=round(SMOOTHNESS_FACTOR * min(smooths), 6),
        min_agreement=round(floor, 6),
        min_overlap=MIN_OVERLAP,
        calibration={**calibration, "messages": len(messages), "agreements": len(agreements),
                     "gain": _quantiles(gains), "smoothness": _quantiles(smooths), "agreement": _quantiles(agreements),
                     "margins": {"gain_low": GAIN_MARGIN_LOW, "gain_high": GAIN_MARGIN_HIGH, "smoothness_factor": SMOOTHNESS_FACTOR,
                                 "agreement_quantile": AGREEMENT_QUANTILE, "agreement": agreement_margin}},
    )


def _quantiles(values) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    if not len(v):
        return {}
    return {q: round(float(np.quantile(v, p)), 4) for q, p in (("min", 0.0), ("p02", 0.02), ("p10", 0.1), ("median", 0.5), ("max", 1.0))}
