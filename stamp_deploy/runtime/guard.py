"""A guard against faulty senders: per message, before fusion, whether to use it (numpy only).

A correctly signed, well-formed message can still carry garbage: a failed
sensor, a corrupted pack, a compromised member. The guard decides from what the
ego can know, in four tests:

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
   neighbour's protocol feature, warped into the ego's frame by the pose its
   header claims, overlaps the ego's own protocol feature (what its adapter
   broadcasts), the two maps' *detail* must agree. Both live in the group's
   protocol space, the one space every member's adapter was fitted to, and
   differ only by what each vehicle saw; the test runs before any reverter.
   Detail is what is left of a map after subtracting its local mean over
   :data:`DETAIL_CELLS` cells (the objects and edges, not each sensor's slow
   fall-off with range), computed on 2 x 2 pooled cells, which keeps the test
   cheap beside the reverter; the Pearson correlation of the two details over
   the overlap must reach the calibrated floor. A replayed, misregistered or
   fabricated map puts its objects where the ego sees none. With too little
   overlap the consensus test abstains. The floor is the sender's model's
   (the model its credential names) when the profile was calibrated on that
   model's traffic: members' adapters agree with the ego to different
   degrees (on the embedded world's test scenes, a LiDAR detector's messages
   agreed with another LiDAR detector ego up to twice as well as a camera's
   did), and one floor for all lets the best-agreeing model's misregistered
   messages through; each model's floor is chosen at export by what it costs
   and saves the ego's own task (:mod:`stamp_deploy.export.guard_profile`). Why the protocol space: it is where the members'
   messages are comparable without a reverter's own signature on them, and in
   an exploratory probe on 16 test scenes it separated shifted and wrongly
   posed maps from clean ones better than the reverted maps in the ego's local
   space did; what the test catches is measured by ``stamp eval robust``
   (docs/results.md, section robust).
3. **Witnesses**: the consensus of ROBOSAC is among the collaborators, not
   only with the ego. Where a message overlaps, inside the ego's grid, the
   message of another member that runs *another* model (its credential names
   it; a fault of a model's pack or software is shared by all its senders, so
   they are no independent witnesses of each other), the two maps' detail is
   correlated over the cells both cover, as in the consensus test; the
   message's *witness* score is the best such correlation. A witnessed
   message is believed when the ego's own view or a witness vouches for it:
   the better of its agreement and its witness score must reach the sender
   model's witness floor (an unwitnessed one is judged by the consensus test
   alone, at that model's agreement floor). An ego that sees little itself (a
   camera beside LiDAR senders) cannot tell a misregistered LiDAR map from a
   good one on its own view's word, but two LiDAR maps of the same street
   agree where both are right: in ``stamp eval robust`` on 200 of the
   embedded world's test scenes at pose noise 0.4, with the guard of profile
   version 4 (before the registration test), the witness score of a LiDAR detector's messages beside the camera had
   median 0.28 clean, 0.05 shifted by 8 cells and 0.015 wrongly posed (119
   witnessed messages each; the clean ones reach down to -0.06, so the tails
   overlap). Only messages that pass the plausibility tests witness.
4. **Registration**: a map in register agrees with what sees the same
   street best where its header puts it; a shifted or wrongly posed one
   agrees better somewhere else, whatever the level of its agreement (which
   differs by ego and model, and is what leaves the tests above weak against
   misregistration). Against each reference (the ego's own view, and each
   witness), the message is correlated, as in the consensus test, at the
   claimed alignment and shifted by every offset of
   :data:`REGISTRATION_OFFSETS` pooled cells (4 to 12 cells of the protocol
   grid); its *registration* score is the mean over the references of the
   correlation at the claimed alignment less the best at an offset, and must
   reach the sender model's registration floor (``model_registration``). The
   correlations at every offset come at once from the maps' spectra
   (:class:`Spectrum`, the cross-correlation theorem), each map's computed once
   per frame. In the guard calibration of the road-segmentation ego on 96
   validation scenes of the embedded world (its profile's calibration record),
   a LiDAR detector's clean messages scored from -0.12 up (median 0.01), the
   same messages under headers 4 to 12 cells off at most -0.01 (median -0.13).

A message is judged with the others of its frame (:meth:`Guard.decide`):
each is first made a :class:`View` (its plausibility scores and its pooled map
warped into the ego's frame, computed once), then every test reads the views.
:func:`consensus_refusal` is the one rule the engine, the evaluation and the
export's calibration apply to the consensus scores.

Thresholds are calibrated at export time on clean messages of real scenes (the
group members' adapters' features when the export is given the group's fits,
else the protocol model's and the ego's own adapter's; and the ego's agreement
with them), with margins that keep false refusals rare; every decision returns
its scores so the engine and the evaluation log them. The warp is the field's
(``affine_grid`` and bilinear ``grid_sample`` with zero padding and
align_corners=False) in numpy, :func:`warp_map`, so the engine and the torch
evaluation judge with the same code.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..geometry.pose import bev_affine_theta, relative_transform

__all__ = [
    "GuardProfile",
    "Judgement",
    "View",
    "Guard",
    "plausibility",
    "agreement",
    "detail",
    "warp_map",
    "message_theta",
    "consensus_refusal",
    "best_witness",
    "warp_pooled",
    "Spectrum",
    "spectrum",
    "registration",
    "REGISTRATION_OFFSETS",
    "pooled",
    "overlap_correlation",
    "DETAIL_CELLS",
    "PROFILE_VERSION",
]

_EPS = 1e-6
PROFILE_VERSION = 5  # 5: registration (4: witnesses; 3: consensus in the protocol space; 2: reverted maps; 1: saliency)
POOL = 2  # the consensus test works on POOL x POOL cell means
DETAIL_CELLS = 9  # the local mean the consensus test subtracts: over this many cells of each axis (at full resolution)
# The registration test compares the correlation at the claimed alignment with that at every offset of at least
# REGISTRATION_OFFSETS[0] and at most REGISTRATION_OFFSETS[1] pooled cells along either axis (Chebyshev distance).
REGISTRATION_OFFSETS = (2, 6)


@dataclass(frozen=True)
class GuardProfile:
    """What the guard knows of clean messages of a group, for one ego (recorded in that ego's pack)."""

    spread: list[float]  # per protocol channel: mean over reference messages of log(spatial std + eps)
    gain_range: list[
        float
    ]  # [low, high]: refuse a gain outside (gain: mean over channels of log spread minus the reference)
    min_smoothness: float  # refuse below: mean neighbour-cell correlation of the channels
    min_agreement: float  # refuse below: correlation of the detail of the ego's own protocol feature and the neighbour's, over the overlap
    min_overlap: float = 0.1  # fraction of the ego's grid the neighbour must cover for the consensus test to judge
    model_agreement: dict = field(default_factory=dict)  # sender model (its credential's) -> its own min_agreement
    model_witness: dict = field(
        default_factory=dict
    )  # sender model -> the floor of its witness score (absent: no test)
    model_registration: dict = field(
        default_factory=dict
    )  # sender model -> the floor of its registration score (absent: no test)
    calibration: dict = field(default_factory=dict)  # how it was measured: split, scenes, messages, quantiles
    version: int = PROFILE_VERSION  # what the thresholds are thresholds of (:data:`PROFILE_VERSION`)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "guard profile") -> "GuardProfile":
        version = data.get("version", 1) if isinstance(data, dict) else None
        if version != PROFILE_VERSION:
            raise ValueError(
                f"{where}: version {version}, this engine's guard reads version {PROFILE_VERSION} "
                "(its tests changed): export the pack again"
            )
        try:
            profile = cls(**data)
        except TypeError as exc:
            raise ValueError(f"{where}: {exc}") from None
        band = profile.gain_range
        if not isinstance(band, list) or len(band) != 2:
            raise ValueError(f"{where}: gain_range must be [low, high]")
        floors = []
        for name in ("model_agreement", "model_witness", "model_registration"):
            table = getattr(profile, name)
            if not isinstance(table, dict) or not all(isinstance(k, str) and k for k in table):
                raise ValueError(f"{where}: {name} must map model refs to floors")
            floors += list(table.values())
        numbers = [*band, profile.min_smoothness, profile.min_agreement, profile.min_overlap, *profile.spread, *floors]
        if (
            not profile.spread
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers)
            or band[0] > band[1]
        ):
            raise ValueError(f"{where}: every threshold and spread must be a finite number, gain_range low <= high")
        return profile


@dataclass(frozen=True)
class Judgement:
    """One message's decision and its scores (None: the test did not run)."""

    accepted: bool
    reason: str | None  # "gain", "smoothness", "registration", "witnesses", "agreement", or None when accepted
    gain: float
    smoothness: float
    agreement: float | None
    overlap: float | None
    floor: float | None = None  # the agreement floor applied: the sender model's, else the group's
    witness: float | None = None  # the best agreement with another model's message over their common overlap
    witness_floor: float | None = None  # the witness floor applied (None: the test did not judge)
    registration: float | None = None  # the mean registration contrast over the ego's view and the witnesses
    registration_floor: float | None = None  # the registration floor applied (None: the test did not judge)

    def to_dict(self) -> dict:
        return asdict(self)


def plausibility(protocol_bev: np.ndarray, spread: np.ndarray) -> tuple[float, float]:
    """(gain, smoothness) of a (C, H, W) protocol feature against the reference log spreads ``spread`` (C,)."""
    x = _float32(protocol_bev)
    c = x - x.mean((1, 2), keepdims=True)
    energy = np.einsum("chw,chw->c", c, c)
    std = np.sqrt(energy / (x.shape[1] * x.shape[2]))
    gain = float(np.mean(np.log(std + _EPS) - spread))
    num = np.einsum("chw,chw->c", c[:, :, 1:], c[:, :, :-1]) + np.einsum("chw,chw->c", c[:, 1:, :], c[:, :-1, :])
    live = std > _EPS
    smooth = float(np.mean(num[live] / (2 * energy[live] + _EPS))) if live.any() else 0.0
    return gain, smooth


@functools.cache
def _half_table() -> np.ndarray:
    """(65536,) float32: the value of every float16, by its bits."""
    return np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


def _float32(x: np.ndarray) -> np.ndarray:
    """``x`` as float32: a float16 map (as messages travel) looked up in :func:`_half_table` by its bits, the
    values numpy's cast gives, in less time."""
    x = np.asarray(x)
    if x.dtype == np.float16:
        return np.take(_half_table(), x.view(np.uint16))
    return np.asarray(x, dtype=np.float32)


def _channel_rows(c: int, n: int) -> np.ndarray:
    """(C, n) float32 zeros whose rows lie an odd number of 64-byte lines apart: at a power-of-two distance (a
    32 x 32 map's 4 KiB) the channels of a cell fall in the same cache sets, which makes a copy that turns channels
    into cells, or back, much slower."""
    lines = -(-n // 16)
    return np.zeros((c, 16 * (lines | 1)), np.float32)[:, :n]


def pooled(x: np.ndarray) -> np.ndarray:
    """(C, H // POOL, W // POOL): POOL x POOL means of a (C, H, W) map (a ragged last row or column left out);
    a map smaller than POOL cells as it is. Each channel's cells are contiguous, the channels
    :func:`_channel_rows` apart."""
    x = _float32(x)
    c, h, w = x.shape[0], x.shape[1] // POOL, x.shape[2] // POOL
    if not h or not w:
        return x
    cells = x[:, : h * POOL, : w * POOL].reshape(c, h, POOL, w, POOL)
    total = cells[:, :, 0, :, 0] + cells[:, :, 0, :, 1]  # the cells of a pool added row by row, left to right
    for i, j in [(i, j) for i in range(POOL) for j in range(POOL)][2:]:
        total += cells[:, :, i, :, j]
    total *= 1.0 / POOL**2
    out = _channel_rows(c, h * w)
    out[...] = total.reshape(c, -1)
    return out.reshape(c, h, w)


def _box_sum(x: np.ndarray, k: int) -> np.ndarray:
    """Sums over the k x k box centred on every cell of an (H, W) map (zeros outside; k odd): k shifted additions
    along each axis, the nearer-to-the-start neighbours first."""
    p = k // 2
    h, w = x.shape
    bordered = np.zeros((h + 2 * p, w + 2 * p), x.dtype)
    bordered[p : p + h, p : p + w] = x
    rows = _shifted_sums(bordered.reshape(-1), p, w + 2 * p)
    return _shifted_sums(rows, p, 1).reshape(bordered.shape)[p : p + h, p : p + w]


def _shifted_sums(flat: np.ndarray, p: int, step: int) -> np.ndarray:
    """For a map bordered by p zero cells on every side and flattened, ``step`` elements apart from one cell to the
    next along the axis summed over: the sums over the 2p + 1 cells centred on every cell along that axis, added in
    the order of the offsets -p, ..., p, each shift one addition over the whole map (a shift never reaches past the
    border into another row; the border's own sums are not meaningful)."""
    n, out = flat.size, np.zeros_like(flat)
    for s in range(-p, p + 1):
        out[p * step : n - p * step] += flat[(p + s) * step : n + (s - p) * step]
    return out


def _hwc(x: np.ndarray) -> np.ndarray:
    """A (C, H, W) map as a C-contiguous (H, W, C) array, each cell's channels side by side (no copy when ``x`` is
    the transpose of one)."""
    t = np.moveaxis(np.asarray(x), 0, -1)
    return t if t.flags.c_contiguous else np.ascontiguousarray(t)


def _box() -> int:
    """The side, in pooled cells, of the box whose local mean :func:`detail` subtracts."""
    return max(3, DETAIL_CELLS // POOL) | 1


def detail(x: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """(C, K): a (C, H, W) map less its local mean over the covered cells of a box of :data:`DETAIL_CELLS` // POOL
    pooled cells, at the K covered cells (``covered``: (H, W) boolean, on the map's pooled grid)."""
    return _Detail(x, covered).values


class _Detail:
    """The :func:`detail` of a (C, H, W) map over its ``covered`` cells, computed on the part of the grid within a
    box of a covered cell (no other cell takes part) with each cell's channels side by side, read at the covered
    cells (``values``, (C, K), stored cell by cell) or laid out on the whole grid (:meth:`on_grid`)."""

    def __init__(self, x: np.ndarray, covered: np.ndarray):
        x, covered = _hwc(x), np.asarray(covered, dtype=bool)
        height, width, c = x.shape
        self.shape, dtype = (c, height, width), np.result_type(x.dtype, np.float32)
        rows, cols = np.flatnonzero(covered.any(1)), np.flatnonzero(covered.any(0))
        if not len(rows):
            self.cells, self._values = np.zeros(0, np.int64), np.zeros((0, c), dtype)
            return
        k = _box()
        p = k // 2
        ys = slice(max(0, rows[0] - p), rows[-1] + p + 1)
        xs = slice(max(0, cols[0] - p), cols[-1] + p + 1)
        m = covered[ys, xs]
        h, w = m.shape
        weight = m.astype(np.float32)
        bordered = np.zeros((h + 2 * p, w + 2 * p, c), dtype)
        np.multiply(x[ys, xs], weight[..., None], out=bordered[p : p + h, p : p + w])
        sums = _shifted_sums(_shifted_sums(bordered.reshape(-1), p, (w + 2 * p) * c), p, c).reshape(-1, c)
        counts = np.maximum(_box_sum(weight, k), 1.0).reshape(-1)
        inside = np.flatnonzero(m)  # the covered cells, row-major, within the part
        row, col = inside // w, inside % w
        self.cells = (row + ys.start) * width + col + xs.start  # within the grid
        self._values = (
            np.take(x.reshape(-1, c), self.cells, axis=0)
            - np.take(sums, (row + p) * (w + 2 * p) + col + p, axis=0) / counts[inside][:, None]
        )

    @property
    def values(self) -> np.ndarray:
        """(C, K): the detail at the K covered cells, row-major."""
        return self._values.T

    def on_grid(self) -> np.ndarray:
        """(C, H, W) float32: the detail at the covered cells, zero elsewhere (each channel's cells contiguous)."""
        c, h, w = self.shape
        cells = np.zeros((h * w, c), np.float32)
        cells[self.cells] = self._values
        full = _channel_rows(c, h * w)
        full[...] = cells.T
        return full.reshape(c, h, w)


def warp_map(x: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the (C, H, W) map ``x`` warped by the 2x3 ``theta`` onto a grid of its own size, (H, W) boolean: the cells
    whose sample falls inside ``x``): ``affine_grid`` and bilinear ``grid_sample`` with zero padding and
    align_corners=False, as :func:`stamp_deploy.geometry.pose.bev_affine_theta` means its theta. Each corner of the
    samples is gathered at once, every cell's channels together, from the map bordered by a row and column of zeros,
    where a corner outside the map reads zero (a sample that is not finite reads zeros only); the warped map is the
    transpose of an (H, W, C) array."""
    x = np.asarray(x, dtype=np.float32)
    t = np.asarray(theta, dtype=np.float64).reshape(2, 3)
    c, h, w = x.shape
    u, v = _cell_centres(h, w)
    su, sv = t[0, 0] * u + t[0, 1] * v + t[0, 2], t[1, 0] * u + t[1, 1] * v + t[1, 2]
    # a sample more than a cell outside the map reads only zeros wherever it is: clamp it there
    ix = np.clip(np.nan_to_num(((su + 1) * w - 1) / 2, nan=-2.0), -2.0, w + 1.0)
    iy = np.clip(np.nan_to_num(((sv + 1) * h - 1) / 2, nan=-2.0), -2.0, h + 1.0)
    x0, y0 = np.floor(ix), np.floor(iy)
    fx, fy = (ix - x0).astype(np.float32).reshape(-1, 1), (iy - y0).astype(np.float32).reshape(-1, 1)
    x0, y0 = x0.astype(np.int64).reshape(-1), y0.astype(np.int64).reshape(-1)
    bordered = np.zeros((h + 2, w + 2, c), np.float32)
    bordered[1:-1, 1:-1] = np.moveaxis(x, 0, -1)
    flat = bordered.reshape(-1, c)
    rows = [(np.clip(y0 + d, -1, h) + 1) * (w + 2) for d in (0, 1)]  # of the bordered map; outside: its border
    cols = [np.clip(x0 + d, -1, w) + 1 for d in (0, 1)]
    out = None
    for dy, dx, weight in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
        corner = flat[rows[dy] + cols[dx]]
        corner *= weight
        if out is None:
            out = corner
        else:
            out += corner
    return np.moveaxis(out.reshape(h, w, c), -1, 0), (np.abs(su) <= 1) & (np.abs(sv) <= 1)


@functools.lru_cache(maxsize=8)
def _cell_centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """((H, W) u, (H, W) v): the normalised coordinates of the cell centres of an (H, W) grid, as ``affine_grid``
    with align_corners=False places them (read-only)."""
    u, v = np.meshgrid((2 * np.arange(w) + 1) / w - 1, (2 * np.arange(h) + 1) / h - 1)
    u.flags.writeable = v.flags.writeable = False
    return u, v


def message_theta(sender_pose, ego_pose, spec) -> np.ndarray:
    """The 2x3 warp of a BEV map on grid ``spec`` (a FeatureSpec) sent from ``sender_pose`` into the frame of the ego
    at ``ego_pose`` (6 numbers each): what the consensus test warps a message by (on the protocol grid) and the
    engine's ``reverter_warp`` its reverted map (on the local grid)."""
    rel = relative_transform(np.asarray(sender_pose, dtype=np.float64), np.asarray(ego_pose, dtype=np.float64))
    return bev_affine_theta(rel, spec, spec)


def _correlation(a: np.ndarray, b: np.ndarray, covered: np.ndarray) -> float | None:
    """The Pearson correlation of the :func:`detail` of two pooled (C, H, W) maps over ``covered`` (None: constant)."""
    return _pearson(detail(a, covered), detail(b, covered))


def _pearson(da: np.ndarray, db: np.ndarray) -> float | None:
    """The Pearson correlation of two (C, K) details over their K cells, each channel about its mean (None:
    constant)."""
    da = da - da.mean(1, keepdims=True)
    db = db - db.mean(1, keepdims=True)
    den = math.sqrt(float(np.einsum("ck,ck->", da, da)) * float(np.einsum("ck,ck->", db, db)))
    return float(np.einsum("ck,ck->", da, db)) / den if den > _EPS else None


def overlap_correlation(a: np.ndarray, b: np.ndarray, covered: np.ndarray) -> tuple[float | None, float]:
    """(:func:`_correlation` over ``covered``, None with fewer than 4 cells; the covered fraction of the grid)."""
    return (None if covered.sum() < 4 else _correlation(a, b, covered)), float(covered.mean())


def agreement(own: np.ndarray, neighbour: np.ndarray, theta: np.ndarray) -> tuple[float | None, float]:
    """(correlation of the two maps' detail over the overlap or None when constant, overlap fraction) of two
    (C, H, W) protocol features: ``own``, the ego's (its adapter's output), and ``neighbour``, a neighbour's as
    sent, warped into the ego's frame by ``theta`` (2x3, :func:`message_theta` of the pose its header claims). The
    overlap is where the warped map samples the neighbour's grid."""
    b, covered = warp_map(pooled(neighbour), theta)
    return overlap_correlation(pooled(own), b, covered)


def consensus_refusal(
    agree: float | None,
    overlap: float | None,
    witness: float | None,
    floor: float,
    witness_floor: float,
    min_overlap: float,
    registration: float | None = None,
    registration_floor: float = -math.inf,
) -> str | None:
    """Why the consensus tests refuse a plausible message, None when they do not: "registration" when its
    ``registration`` score (not None) is below ``registration_floor``; else, witnessed (``witness`` not None),
    "witnesses" when neither its agreement with the ego's view (over an overlap of at least ``min_overlap``) nor
    its witness score reaches ``witness_floor``; else "agreement" when that agreement is below ``floor``. A message
    is refused when the registration test or the others refuse it: the registration test alone is this rule with
    ``floor`` and ``witness_floor`` at -1 (no correlation is below), the others alone this rule without
    ``registration_floor``, which is how the export's calibration counts refusals at every combination of floors.
    The one rule the guard and its calibration (:mod:`stamp_deploy.export.guard_profile`) apply."""
    if registration is not None and not registration >= registration_floor:
        return "registration"
    own = agree if agree is not None and overlap is not None and overlap >= min_overlap else None
    if witness is not None:
        return None if max(witness, -math.inf if own is None else own) >= witness_floor else "witnesses"
    return "agreement" if own is not None and not own >= floor else None


@dataclass(frozen=True)
class View:
    """One message as the guard sees it: its plausibility scores, the model its sender runs (its credential's; None:
    unknown), and its pooled protocol map warped into the ego's frame with the cells it covers (None: no pose)."""

    gain: float
    smoothness: float
    model: str | None = None
    warped: np.ndarray | None = None
    covered: np.ndarray | None = None


class Guard:
    """Judge messages with a :class:`GuardProfile`."""

    def __init__(self, profile: GuardProfile):
        self.profile = profile
        self._spread = np.asarray(profile.spread, dtype=np.float32)

    def view(self, protocol_bev: np.ndarray, theta: np.ndarray | None = None, model: str | None = None) -> View:
        """The :class:`View` of one message: its (C', H', W') protocol feature, ``theta`` the 2x3 warp into the ego's
        frame (the :func:`message_theta` of the pose its header claims; None: no consensus tests) and ``model`` the
        model its credential names."""
        x = np.asarray(protocol_bev)
        if x.ndim != 3 or x.shape[0] != len(self._spread):
            raise ValueError(
                f"guard: protocol feature of shape {list(x.shape)}, the profile has {len(self._spread)} channels"
            )
        x = _float32(x)  # once, for the plausibility tests and the pooled map alike
        gain, smooth = plausibility(x, self._spread)
        warped, covered = (None, None) if theta is None else warp_pooled(x, theta)
        return View(gain, smooth, model if isinstance(model, str) and model else None, warped, covered)

    def decide(self, views: list[View], own: np.ndarray | None = None) -> list[Judgement]:
        """The judgements of one frame's messages (their :meth:`view`), with the ego's own protocol feature ``own``
        (C', H', W'; None: no consensus with the ego's view): each message's witnesses are the others that pass the
        plausibility tests and whose senders run another known model."""
        mine = None if own is None else np.moveaxis(_hwc(pooled(own)), -1, 0)  # laid out as the warped maps are
        for v in views:
            if mine is not None and v.warped is not None and mine.shape != v.warped.shape:
                raise ValueError(
                    f"guard: the ego's own protocol feature has shape {list(np.shape(own))}, "
                    f"a message pools to {list(v.warped.shape)} (the ego's {list(mine.shape)})"
                )
        frame = _Frame(views, [self._implausible(v) is None for v in views], mine)
        return [self._judge(i, frame) for i in range(len(views))]

    def judge(
        self,
        protocol_bev: np.ndarray,
        own: np.ndarray | None = None,
        theta: np.ndarray | None = None,
        model: str | None = None,
    ) -> Judgement:
        """Decide on one message alone (no witnesses): its (C', H', W') protocol feature, and (for the consensus test)
        the ego's own protocol feature ``own`` (C', H', W') with ``theta``, the 2x3 warp of the message into the ego's
        frame (the :func:`message_theta` of the pose its header claims). ``model``: the model the sender runs, as its
        credential names it; its messages must reach that model's floor when the profile has one, else the group's."""
        if own is not None and np.shape(own) != np.shape(protocol_bev):
            raise ValueError(
                f"guard: the ego's own protocol feature has shape {list(np.shape(own))}, "
                f"the message {list(np.shape(protocol_bev))}"
            )
        return self.decide([self.view(protocol_bev, theta, model)], own)[0]

    def _implausible(self, v: View) -> str | None:
        p = self.profile
        if not p.gain_range[0] <= v.gain <= p.gain_range[1]:
            return "gain"
        return None if v.smoothness >= p.min_smoothness else "smoothness"

    def _judge(self, i: int, frame: "_Frame") -> Judgement:
        p, v, mine = self.profile, frame.views[i], frame.mine
        agree, overlap = (None, None) if mine is None or v.warped is None else frame.agreement(i)
        floor = p.model_agreement.get(v.model, p.min_agreement) if v.model else p.min_agreement
        witness_floor = p.model_witness.get(v.model) if v.model else None
        registration_floor = p.model_registration.get(v.model) if v.model else None
        witness = score = None
        if witness_floor is not None and v.warped is not None:
            witness = _best_of([frame.pair(i, j) for j in frame.witnesses(i)], p.min_overlap)
        if registration_floor is not None and v.warped is not None and frame.plausible[i]:
            score = registration(frame.spectrum(i), frame.references(i), p.min_overlap)
        reason = self._implausible(v) or consensus_refusal(
            agree,
            overlap,
            witness,
            floor,
            -1.0 if witness_floor is None else witness_floor,
            p.min_overlap,
            score,
            -math.inf if registration_floor is None else registration_floor,
        )
        return Judgement(
            reason is None,
            reason,
            v.gain,
            v.smoothness,
            agree,
            overlap,
            None if agree is None else floor,
            witness,
            None if witness is None else witness_floor,
            score,
            None if score is None else registration_floor,
        )


class _Frame:
    """One frame's views as :meth:`Guard.decide` judges them: which pass the plausibility tests, the ego's pooled
    view, and what the tests read of them, each computed once when a test first needs it: every message's
    :func:`detail` over the cells it covers, the correlation of every two messages over the cells both cover (the
    same whichever of the two is judged) and every map's :class:`Spectrum`."""

    def __init__(self, views: list[View], plausible: list[bool], mine: np.ndarray | None):
        self.views, self.plausible, self.mine = views, plausible, mine
        self._details: dict = {}
        self._pairs: dict = {}
        self._spectra: dict = {}

    def witnesses(self, i: int) -> list[int]:
        """The messages that may witness message ``i``: plausible, posed, from a sender of another known model."""
        v = self.views[i]
        return [
            j
            for j, w in enumerate(self.views)
            if j != i and self.plausible[j] and w.model and w.model != v.model and w.warped is not None
        ]

    def detail(self, i: int | None) -> "_Detail | None":
        """The :func:`detail` of message ``i`` over the cells it covers (None: the ego's own view over its whole
        grid); None when it covers fewer than 4 cells."""
        if i not in self._details:
            x, covered = (
                (self.mine, np.ones(self.mine.shape[1:], bool))
                if i is None
                else (self.views[i].warped, self.views[i].covered)
            )
            self._details[i] = _Detail(x, covered) if covered.sum() >= 4 else None
        return self._details[i]

    def agreement(self, i: int) -> tuple[float | None, float]:
        """:func:`overlap_correlation` of the ego's view and message ``i`` over the cells the message covers."""
        covered = self.views[i].covered
        d = self.detail(i)
        return (None if d is None else _pearson(detail(self.mine, covered), d.values)), float(covered.mean())

    def pair(self, i: int, j: int) -> tuple[float | None, float]:
        """:func:`overlap_correlation` of messages ``i`` and ``j`` over the cells both cover."""
        key = (min(i, j), max(i, j))
        if key not in self._pairs:
            a, b = self.views[key[0]], self.views[key[1]]
            self._pairs[key] = overlap_correlation(a.warped, b.warped, a.covered & b.covered)
        return self._pairs[key]

    def spectrum(self, i: int | None) -> "Spectrum":
        """Message ``i``'s :class:`Spectrum` (None: the ego's own view, covering its whole grid)."""
        if i not in self._spectra:
            x = self.mine if i is None else self.views[i].warped
            covered = np.ones(x.shape[1:], bool) if i is None else self.views[i].covered
            d = self.detail(i)
            self._spectra[i] = _spectrum(np.zeros(x.shape, np.float32) if d is None else d.on_grid(), covered)
        return self._spectra[i]

    def references(self, i: int) -> list["Spectrum"]:
        """What message ``i``'s registration is measured against: the ego's own view and its witnesses."""
        refs = [] if self.mine is None else [self.spectrum(None)]
        return refs + [self.spectrum(j) for j in self.witnesses(i)]


def warp_pooled(x: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (C, H, W) protocol feature pooled as the consensus tests pool it and warped by ``theta`` (2x3) into the
    ego's frame, with the cells it covers: what :func:`best_witness` compares."""
    return warp_map(pooled(x), theta)


def best_witness(warped: np.ndarray, covered: np.ndarray, witnesses, min_overlap: float) -> float | None:
    """The best :func:`_correlation` of one pooled, warped message ``warped`` (its ``covered`` cells) with the
    ``witnesses`` ((warped, covered) each, in the same frame) over the cells both cover, among those that cover at
    least ``min_overlap`` of the grid together; None without one."""
    return _best_of([overlap_correlation(warped, other, covered & theirs) for other, theirs in witnesses], min_overlap)


def _best_of(correlations, min_overlap: float) -> float | None:
    """The best correlation of ``correlations`` ((correlation or None, overlap fraction) each, in the witnesses'
    order; the first of equals) over an overlap of at least ``min_overlap``; None without one."""
    best = None
    for r, frac in correlations:
        if r is not None and frac >= min_overlap and (best is None or r > best):
            best = r
    return best


@dataclass(frozen=True)
class Spectrum:
    """A pooled map's detail over the cells it covers (zero elsewhere) in the frequency domain, on its grid padded by
    the largest offset of :data:`REGISTRATION_OFFSETS` (no offset up to it wraps around): what :func:`registration`
    correlates at every offset at once."""

    detail: np.ndarray  # (C, H', W' // 2 + 1) rfft2 of the detail on the padded (H', W') grid
    energy: np.ndarray  # (H', W' // 2 + 1) rfft2 of the detail's squared norm per cell
    covered: np.ndarray  # (H', W' // 2 + 1) rfft2 of the covered cells
    size: tuple  # (H, W)


def spectrum(warped: np.ndarray, covered: np.ndarray) -> Spectrum:
    """The :class:`Spectrum` of a pooled (C, H, W) map ``warped`` over its ``covered`` (H, W) cells."""
    covered = np.asarray(covered, dtype=bool)
    return _spectrum(
        _Detail(warped, covered).on_grid() if covered.sum() >= 4 else np.zeros(np.shape(warped), np.float32), covered
    )


def _spectrum(full: np.ndarray, covered: np.ndarray) -> Spectrum:
    """The :class:`Spectrum` of a map whose :func:`detail` over its ``covered`` cells is ``full`` (C, H, W; zero
    elsewhere)."""
    h, w = covered.shape
    pad = _padded((h, w))
    return Spectrum(
        np.fft.rfft2(full, pad),
        np.fft.rfft2(np.einsum("chw,chw->hw", full, full), pad),
        np.fft.rfft2(covered.astype(np.float32), pad),
        (h, w),
    )


def registration(message: Spectrum, references, min_overlap: float) -> float | None:
    """The registration score of a message (its :class:`Spectrum`): over the ``references`` (Spectrum each: the
    ego's own view, the witnesses) that it overlaps by at least ``min_overlap`` of the grid, the mean of the
    correlation of the two details at the claimed alignment less the best correlation at any offset of
    :data:`REGISTRATION_OFFSETS` pooled cells (message shifted by the offset, over the cells both then cover, at
    least ``min_overlap`` of them). A map in register agrees best where its header puts it; a shifted or wrongly
    posed one agrees better somewhere else, whatever its agreement's level. None without a reference."""
    contrasts, conj = [], None
    for ref in references:
        conj = np.conj(message.detail) if conj is None else conj  # the message's, for every reference
        c, ok = _shifted_correlations(ref, message, min_overlap, conj)
        ring = _ring(message.size) & ok
        if ok[0, 0] and ring.any():
            contrasts.append(float(c[0, 0] - c[ring].max()))
    return float(np.mean(contrasts)) if contrasts else None


def _shifted_correlations(
    ref: Spectrum, msg: Spectrum, min_overlap: float, conj_detail: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """((H', W') correlation of the reference's detail with the message's shifted by every offset, indexed by the
    offset modulo the padded grid; where it is defined: both details live and the overlap is at least
    ``min_overlap``). The detail being locally mean-free, the correlation is taken about zero. ``conj_detail``: the
    complex conjugate of the message's detail spectrum, when the caller has it. The four inverse transforms run as
    one."""
    h, w = msg.size
    pad = _padded(msg.size)
    conj_detail = np.conj(msg.detail) if conj_detail is None else conj_detail
    products = np.stack(
        [
            np.einsum("chw,chw->hw", ref.detail, conj_detail),
            ref.energy * np.conj(msg.covered),
            ref.covered * np.conj(msg.energy),
            ref.covered * np.conj(msg.covered),
        ]
    )
    num, e_ref, e_msg, overlap = np.fft.irfft2(products, pad)
    overlap = overlap / (h * w)
    den = np.sqrt(np.maximum(e_ref, 0.0) * np.maximum(e_msg, 0.0))
    ok = (den > _EPS) & (overlap >= min_overlap - 1e-6)
    return np.where(ok, num / np.where(ok, den, 1.0), 0.0), ok


def _padded(size: tuple) -> tuple[int, int]:
    """The grid an (H, W) map's :class:`Spectrum` lives on: each axis longer by the largest offset, rounded up to a
    multiple of 8 (an FFT of 38 points, 2 x 19, takes twice as long as one of 40)."""
    return tuple(-(-(n + REGISTRATION_OFFSETS[1]) // 8) * 8 for n in size)


@functools.lru_cache(maxsize=8)
def _ring(size: tuple) -> np.ndarray:
    """(H', W') boolean: the offsets of :data:`REGISTRATION_OFFSETS` on the padded grid of an (H, W) map."""
    h, w = _padded(size)
    dy, dx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    dy, dx = np.minimum(dy, h - dy), np.minimum(dx, w - dx)
    cheb = np.maximum(dy, dx)
    return (cheb >= REGISTRATION_OFFSETS[0]) & (cheb <= REGISTRATION_OFFSETS[1])
