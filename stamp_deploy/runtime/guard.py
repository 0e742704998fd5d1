"""A guard against faulty senders: per message, before fusion, whether to use it (numpy only).

A correctly signed, well-formed message can still carry garbage: a failed
sensor, a corrupted pack, a compromised member. The guard decides from what the
ego can know, in two tests:

1. **Plausibility** of the protocol feature (the payload) against the group's
   protocol statistics, measured at export time on real scenes and recorded in
   the pack (:class:`GuardProfile`), in the manner of MADE's statistical test:
   the feature's *gain* (mean over channels of the log spatial spread, against
   the reference's) must lie in the calibrated band: amplified features rise
   above it, dead ones fall far below (the band is wider below: an adapter's
   features may be quieter than the protocol model's, and a quiet message
   harms less than a loud one); its *smoothness* (correlation of neighbouring
   cells, averaged over channels), which real BEV features have and noise has
   not.
2. **Consensus** with the ego's own view, in the spirit of ROBOSAC: where the
   neighbour's map (reverted and warped into the ego's frame, as it would be
   fused) overlaps the ego's, the two maps' *detail* must agree. The ego's
   side is its own view through the same pair (its adapter's protocol
   feature, reverted: what the ego would receive from a neighbour standing
   where it stands), so both maps carry the same reverter's signature and
   differ only by what each vehicle saw. Detail is what is left of a map
   after subtracting its local mean over :data:`DETAIL_CELLS` cells (the
   objects and edges, not each sensor's slow fall-off with range), computed
   on 2 x 2 pooled cells, which keeps the test cheap beside the reverter; the
   Pearson correlation of the two details over the overlap must reach the
   calibrated floor. A replayed, misregistered or fabricated map puts its
   objects where the ego sees none. With too little overlap the consensus
   test abstains.

Thresholds are calibrated at export time on clean messages of real scenes (the
group members' adapters' features when the export is given the group's fits,
else the protocol model's and the ego's own adapter's; and the ego's agreement
with them), with margins that keep false refusals rare; every decision returns
its scores so the engine and the evaluation log them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["GuardProfile", "Judgement", "Guard", "plausibility", "agreement", "detail", "DETAIL_CELLS", "PROFILE_VERSION"]

_EPS = 1e-6
PROFILE_VERSION = 2  # 2: the consensus test compares detail against the ego's own view (1: saliency, own map)
POOL = 2  # the consensus test works on POOL x POOL cell means
DETAIL_CELLS = 9  # the local mean the consensus test subtracts: over this many cells of each axis (at full resolution)


@dataclass(frozen=True)
class GuardProfile:
    """What the guard knows of clean messages of a group, for one ego (recorded in that ego's pack)."""

    spread: list[float]  # per protocol channel: mean over reference messages of log(spatial std + eps)
    gain_range: list[float]  # [low, high]: refuse a gain outside (gain: mean over channels of log spread minus the reference)
    min_smoothness: float  # refuse below: mean neighbour-cell correlation of the channels
    min_agreement: float  # refuse below: correlation of the detail of the ego's own view and the neighbour's map over the overlap
    min_overlap: float = 0.1  # fraction of the ego's grid the neighbour must cover for the consensus test to judge
    calibration: dict = field(default_factory=dict)  # how it was measured: split, scenes, messages, quantiles
    version: int = PROFILE_VERSION  # what the thresholds are thresholds of (:data:`PROFILE_VERSION`)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "guard profile") -> "GuardProfile":
        version = data.get("version", 1) if isinstance(data, dict) else None
        if version != PROFILE_VERSION:
            raise ValueError(f"{where}: version {version}, this engine's guard reads version {PROFILE_VERSION} "
                             "(its tests changed): export the pack again")
        try:
            profile = cls(**data)
        except TypeError as exc:
            raise ValueError(f"{where}: {exc}") from None
        band = profile.gain_range
        if not isinstance(band, list) or len(band) != 2:
            raise ValueError(f"{where}: gain_range must be [low, high]")
        numbers = [*band, profile.min_smoothness, profile.min_agreement, profile.min_overlap, *profile.spread]
        if not profile.spread or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers) or band[0] > band[1]:
            raise ValueError(f"{where}: every threshold and spread must be a finite number, gain_range low <= high")
        return profile


@dataclass(frozen=True)
class Judgement:
    """One message's decision and its scores (None: the test did not run)."""

    accepted: bool
    reason: str | None  # "gain", "smoothness", "agreement", or None when accepted
    gain: float
    smoothness: float
    agreement: float | None
    overlap: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def plausibility(protocol_bev: np.ndarray, spread: np.ndarray) -> tuple[float, float]:
    """(gain, smoothness) of a (C, H, W) protocol feature against the reference log spreads ``spread`` (C,)."""
    x = np.asarray(protocol_bev, dtype=np.float32)
    c = x - x.mean((1, 2), keepdims=True)
    energy = np.einsum("chw,chw->c", c, c)
    std = np.sqrt(energy / (x.shape[1] * x.shape[2]))
    gain = float(np.mean(np.log(std + _EPS) - spread))
    num = np.einsum("chw,chw->c", c[:, :, 1:], c[:, :, :-1]) + np.einsum("chw,chw->c", c[:, 1:, :], c[:, :-1, :])
    live = std > _EPS
    smooth = float(np.mean(num[live] / (2 * energy[live] + _EPS))) if live.any() else 0.0
    return gain, smooth


def _pooled(x: np.ndarray) -> np.ndarray:
    """(C, H // POOL, W // POOL): POOL x POOL means of a (C, H, W) map (a ragged last row or column left out);
    a map smaller than POOL cells as it is."""
    x = np.asarray(x, dtype=np.float32)
    h, w = x.shape[1] // POOL, x.shape[2] // POOL
    if not h or not w:
        return x
    out = np.zeros((x.shape[0], h, w), np.float32)
    for i in range(POOL):
        for j in range(POOL):
            out += x[:, i : h * POOL : POOL, j : w * POOL : POOL]
    return out * (1.0 / POOL**2)


def _box_sum(x: np.ndarray, k: int) -> np.ndarray:
    """Sums over the k x k box centred on every cell of the last two axes (zeros outside; k odd): k shifted
    additions along each axis."""
    p, (h, w), lead = k // 2, x.shape[-2:], [(0, 0)] * (x.ndim - 2)
    rows = np.pad(x, lead + [(p, p), (0, 0)])
    rows = sum(rows[..., i : i + h, :] for i in range(k))
    cols = np.pad(rows, lead + [(0, 0), (p, p)])
    return sum(cols[..., i : i + w] for i in range(k))


def detail(x: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """(C, K): a (C, H, W) map less its local mean over the covered cells of a box of :data:`DETAIL_CELLS` // POOL
    pooled cells, at the K covered cells (``covered``: (H, W) boolean, on the map's pooled grid)."""
    k = max(3, DETAIL_CELLS // POOL) | 1
    m = covered.astype(np.float32)
    mean = _box_sum(x * m, k) / np.maximum(_box_sum(m, k), 1.0)
    return (x - mean)[:, covered]


def agreement(view: np.ndarray, neighbour: np.ndarray) -> tuple[float | None, float]:
    """(correlation of the two maps' detail over the overlap or None when constant, overlap fraction) of two
    (C, H, W) maps in the ego's frame: ``view``, the ego's own view through the group's pair (its protocol
    feature reverted), and ``neighbour``, a neighbour's reverted map warped into the ego's frame. The overlap is
    where the warped map is not empty."""
    a, b = _pooled(view), _pooled(neighbour)
    covered = np.abs(b).sum(0) > _EPS
    frac = float(covered.mean())
    if covered.sum() < 4:
        return None, frac
    da, db = detail(a, covered), detail(b, covered)
    da -= da.mean(1, keepdims=True)
    db -= db.mean(1, keepdims=True)
    den = math.sqrt(float(np.einsum("ck,ck->", da, da)) * float(np.einsum("ck,ck->", db, db)))
    return (float(np.einsum("ck,ck->", da, db)) / den if den > _EPS else None), frac


class Guard:
    """Judge messages with a :class:`GuardProfile`."""

    def __init__(self, profile: GuardProfile):
        self.profile = profile
        self._spread = np.asarray(profile.spread, dtype=np.float32)

    def judge(self, protocol_bev: np.ndarray, view: np.ndarray | None = None, neighbour: np.ndarray | None = None) -> Judgement:
        """Decide on one message: its (C', H', W') protocol feature, and (for the consensus test) the ego's own
        view through the group's pair (its own protocol feature reverted, (C, H, W)) with the neighbour's
        reverted map warped into the ego's frame."""
        p = self.profile
        x = np.asarray(protocol_bev)
        if x.ndim != 3 or x.shape[0] != len(self._spread):
            raise ValueError(f"guard: protocol feature of shape {list(x.shape)}, the profile has {len(self._spread)} channels")
        gain, smooth = plausibility(x, self._spread)
        agree, overlap = (None, None) if view is None or neighbour is None else agreement(view, neighbour)
        reason = None
        if not p.gain_range[0] <= gain <= p.gain_range[1]:
            reason = "gain"
        elif not smooth >= p.min_smoothness:
            reason = "smoothness"
        elif agree is not None and overlap >= p.min_overlap and not agree >= p.min_agreement:
            reason = "agreement"
        return Judgement(reason is None, reason, gain, smooth, agree, overlap)
