"""A guard against faulty senders: per message, before fusion, whether to use it (numpy only).

A correctly signed, well-formed message can still carry garbage: a failed
sensor, a corrupted pack, a compromised member. The guard judges each
message from what the ego can know, in two kinds of test, read from one
:class:`GuardProfile` (recorded in the ego's pack, measured at export on clean
validation traffic only: :mod:`stamp_deploy.export.guard_profile`):

**Plausibility: is it a protocol feature at all?** These tests read the
message alone, against the group's protocol feature distribution, the same for
every ego of the group, so a message that is not a protocol feature is refused
whoever receives it and whatever refusing it costs:

1. *Atypicality*, in the manner of MADE's statistical test: a message's
   per-channel statistics (each channel's mean and its log spatial standard
   deviation, 2C numbers) are standardised and whitened against those of the
   group's clean messages (principal components of their variance, the rest of
   the variance pooled), and their mean square must not exceed the calibrated
   ceiling. Levels, signs and the roles of the channels are what a scale,
   an offset, a flipped sign, a permutation of channels or one channel
   amplified change; a real scene's message moves them together in the ways
   that clean traffic shows (a busy street raises every channel's spread),
   which the whitening allows for and a per-channel band does not.
2. *Smoothness*: the correlation of neighbouring cells, averaged over channels,
   which real BEV features have and noise has not.

**Consistency: does it agree with what the ego and the others see?** Where a
plausible message, warped into the ego's frame by the pose its header claims,
covers at least ``min_overlap`` of the ego's grid, its *detail* (the map less
its local mean over :data:`DETAIL_CELLS` cells: objects and edges, not each
sensor's slow fall-off with range, on 2 x 2 pooled cells projected onto the
profile's ``basis``, the few directions of the protocol's channels that carry
most of its variance, which keeps the tests a small part of a reverter's
time) is compared, in the spirit of ROBOSAC:

3. *Texture*: the message's detail over the ego's grid against its detail over
   its own grid (log ratio of their energies per cell); a map made flat where
   the ego is (nothing to compare, nothing for the ego to gain) is refused
   rather than waved through.
4. *Registration*: against the ego's own view (where the ego cannot measure
   it, the best against any one witness) the detail correlation at the
   claimed alignment less the best at any offset
   of :data:`REGISTRATION_OFFSETS` pooled cells (from the maps' spectra,
   :class:`Spectrum`): a map in register agrees best where its header puts
   it; a shifted, wrongly posed or mirrored one agrees better elsewhere.
5. *Agreement* with the ego's own protocol feature: the Pearson correlation of
   the two details over the overlap. It abstains only where the ego sees
   nothing to compare (its own detail there is flat).
6. *Witnesses*: the best detail correlation with the message of another member
   running *another* model (a fault of a model's pack is shared by all its
   senders), over the cells both cover, with at most :data:`MAX_WITNESSES`
   (those that overlap it most), so a frame costs linear time. A witness
   vouches for what the ego cannot see and never overrules what it sees: the
   witness test judges only a message that the agreement test cannot, so a
   colluder sending the same fabricated map does not lift the ego's refusal,
   and a liar cannot get an honest message refused.

Each consistency test has a floor per sender model (the model its credential
names; :class:`Floors`), because members' adapters agree with one ego to
different degrees; every floor is a low quantile of that model's clean scores
on validation scenes, none is switched off, and a model the profile does not
know is judged at the floors of all models' traffic together. Only plausible
messages witness or are registered.

A frame is judged at once (:meth:`Guard.decide`): each message is first made a
:class:`View` (its plausibility scores and its projected, pooled map warped
into the ego's frame), then :meth:`Guard.scores` computes every test's score
and :func:`refusal` applies the floors. The engine, ``stamp eval robust`` and
the export's calibration all call these, so what is calibrated is what runs.
The warp is the field's (``affine_grid`` and bilinear ``grid_sample`` with zero
padding and align_corners=False) in numpy, :func:`warp_map`, so the engine and
the torch evaluation judge with the same code.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from ..geometry.pose import bev_affine_theta, relative_transform
from ..pack.guard_profile import PROFILE_VERSION, Floors, GuardProfile, Plausibility

__all__ = [
    "GuardProfile",
    "Floors",
    "Plausibility",
    "Judgement",
    "Scores",
    "View",
    "Guard",
    "refusal",
    "implausible",
    "channel_statistics",
    "open_profile",
    "Whitening",
    "detail",
    "warp_map",
    "sample_map",
    "message_theta",
    "Spectrum",
    "spectrum",
    "registration",
    "REGISTRATION_OFFSETS",
    "pooled",
    "overlap_correlation",
    "DETAIL_CELLS",
    "PROFILE_VERSION",
    "REASONS",
]

_EPS = 1e-6
POOL = 2  # the consistency tests work on POOL x POOL cell means
DETAIL_CELLS = (
    9  # the local mean the consistency tests subtract: over this many cells of each axis (at full resolution)
)
# The registration test compares the correlation at the claimed alignment with that at every offset of at least
# REGISTRATION_OFFSETS[0] and at most REGISTRATION_OFFSETS[1] pooled cells along either axis (Chebyshev distance).
REGISTRATION_OFFSETS = (2, 6)
MAX_WITNESSES = 3  # the witnesses a message is compared with, at most (those that overlap it most)
# Why the guard refuses, in the order its tests are applied.
REASONS = ("atypical", "smoothness", "texture", "registration", "agreement", "witnesses")


@dataclass(frozen=True)
class Scores:
    """One message's scores in its frame (None: the test could not judge it)."""

    atypicality: float
    smoothness: float
    agreement: float | None = None
    overlap: float | None = None  # the fraction of the ego's grid the message covers (None: no pose)
    witness: float | None = None
    registration: float | None = None
    texture: float | None = None


@dataclass(frozen=True)
class Judgement:
    """One message's decision, its scores and the floors they were held to."""

    accepted: bool
    reason: str | None  # one of :data:`REASONS`, None when accepted
    atypicality: float
    smoothness: float
    agreement: float | None
    overlap: float | None
    witness: float | None = None
    registration: float | None = None
    texture: float | None = None
    floors: dict | None = None  # the sender model's :class:`Floors` (as a dict)

    def to_dict(self) -> dict:
        return asdict(self)


def refusal(s: Scores, profile: GuardProfile, floors: Floors) -> str | None:
    """Why a message with scores ``s`` is refused (one of :data:`REASONS`), None when it is not: the plausibility
    tests against ``profile``, then each consistency test that could judge it against ``floors``; the witnesses
    judge only a message the ego's own view cannot (no agreement score), so a lying witness can neither lift nor
    cause a refusal of what the ego sees. A score that is not a number fails its test. The one rule of the guard,
    at run time and in its calibration."""
    why = implausible(s.atypicality, s.smoothness, profile)
    if why:
        return why
    for reason, score, floor in (
        ("texture", s.texture, floors.texture),
        ("registration", s.registration, floors.registration),
        ("agreement", s.agreement, floors.agreement),
        ("witnesses", s.witness if s.agreement is None else None, floors.witness),  # where the ego cannot see
    ):
        if score is not None and not score >= floor:
            return reason
    return None


def implausible(atypicality: float, smoothness: float, profile: GuardProfile) -> str | None:
    """Why the plausibility tests refuse a message of these scores ("atypical", "smoothness"), None when they do not
    (a score that is not a number fails)."""
    if not atypicality <= profile.plausibility.max_atypicality:
        return "atypical"
    return None if smoothness >= profile.min_smoothness else "smoothness"


def open_profile(channels: int, models=(), basis_channels: int = 8) -> GuardProfile:
    """A profile that accepts every finite message while running every test (each model of ``models`` with floors
    of its own): what a benchmark of the guard's cost or a lab without calibration traffic judges with. Its basis
    is the first ``basis_channels`` channels."""
    lowest = Floors(agreement=-1.0, witness=-1.0, registration=-2.0, texture=-1e9)
    k = min(basis_channels, channels)
    return GuardProfile(
        version=PROFILE_VERSION,
        plausibility=Plausibility(
            center=[0.0] * (2 * channels),
            scale=[1.0] * (2 * channels),
            components=[],
            variances=[],
            residual=1.0,
            max_atypicality=1e300,
        ),
        min_smoothness=-1.0,
        basis=[[1.0 if j == i else 0.0 for j in range(channels)] for i in range(k)],
        floors=lowest,
        model_floors={m: lowest for m in models},
        calibration={"source": "open_profile: no calibration, every test run, nothing refused"},
    )


def channel_statistics(x: np.ndarray) -> tuple[np.ndarray, float]:
    """((2C,) float64: each channel's mean, then each channel's log(spatial std + 1e-6); the smoothness: the mean
    over live channels of the correlation of neighbouring cells) of a (C, H, W) map."""
    x = _float32(x)
    n = x.shape[1] * x.shape[2]
    mean = x.mean((1, 2), dtype=np.float64)
    c = x - mean.astype(np.float32)[:, None, None]
    energy = np.einsum("chw,chw->c", c, c).astype(np.float64)
    std = np.sqrt(energy / n)
    num = (
        np.einsum("chw,chw->c", c[:, :, 1:], c[:, :, :-1]) + np.einsum("chw,chw->c", c[:, 1:, :], c[:, :-1, :])
    ).astype(np.float64)
    live = std > _EPS
    smooth = float(np.mean(num[live] / (2 * energy[live] + _EPS))) if live.any() else 0.0
    return np.concatenate([mean, np.log(std + _EPS)]), smooth


class Whitening:
    """:class:`Plausibility` as arrays, to compute the atypicality of a statistics vector."""

    def __init__(self, p: Plausibility):
        self.center, self.scale = np.asarray(p.center), np.asarray(p.scale)
        self.components = np.asarray(p.components, dtype=np.float64).reshape(len(p.variances), len(p.center))
        self.variances, self.residual = np.asarray(p.variances), p.residual

    def __call__(self, stats: np.ndarray) -> float:
        """The atypicality of a message's statistics (:func:`channel_statistics`): the mean over them of their squared
        whitened values (about 1 for a clean message; infinite when it is not a number)."""
        with np.errstate(over="ignore", invalid="ignore"):
            z = (stats - self.center) / self.scale
            along = self.components @ z
            rest = max(float(z @ z - along @ along), 0.0)
            value = (float(np.sum(along * along / self.variances)) + rest / self.residual) / len(z)
        return value if math.isfinite(value) else math.inf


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
    align_corners=False, as :func:`stamp_deploy.geometry.pose.bev_affine_theta` means its theta."""
    x = np.asarray(x, dtype=np.float32)
    t = np.asarray(theta, dtype=np.float64).reshape(2, 3)
    c, h, w = x.shape
    u, v = _cell_centres(h, w)
    su, sv = t[0, 0] * u + t[0, 1] * v + t[0, 2], t[1, 0] * u + t[1, 1] * v + t[1, 2]
    return sample_map(x, ((sv + 1) * h - 1) / 2, ((su + 1) * w - 1) / 2), (np.abs(su) <= 1) & (np.abs(sv) <= 1)


def sample_map(x: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
    """(C, H', W'): the (C, H, W) map ``x`` sampled bilinearly at the (H', W') cell coordinates ``iy`` (rows) and
    ``ix`` (columns), a cell's centre at its integer index, zero outside the map (``grid_sample``'s zero padding;
    a coordinate that is not finite reads zeros only). Each corner of the samples is gathered at once, every cell's
    channels together, from the map bordered by a row and column of zeros; the result is the transpose of an
    (H', W', C) array."""
    x = np.asarray(x, dtype=np.float32)
    c, h, w = x.shape
    shape = np.shape(iy)
    # a sample more than a cell outside the map reads only zeros wherever it is: clamp it there
    ix = np.clip(np.nan_to_num(np.asarray(ix, np.float64), nan=-2.0), -2.0, w + 1.0)
    iy = np.clip(np.nan_to_num(np.asarray(iy, np.float64), nan=-2.0), -2.0, h + 1.0)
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
    return np.moveaxis(out.reshape(*shape, c), -1, 0)


@functools.lru_cache(maxsize=8)
def _cell_centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """((H, W) u, (H, W) v): the normalised coordinates of the cell centres of an (H, W) grid, as ``affine_grid``
    with align_corners=False places them (read-only)."""
    u, v = np.meshgrid((2 * np.arange(w) + 1) / w - 1, (2 * np.arange(h) + 1) / h - 1)
    u.flags.writeable = v.flags.writeable = False
    return u, v


def message_theta(sender_pose, ego_pose, spec) -> np.ndarray:
    """The 2x3 warp of a BEV map on grid ``spec`` (a FeatureSpec) sent from ``sender_pose`` into the frame of the ego
    at ``ego_pose`` (6 numbers each): what the consistency tests warp a message by (on the protocol grid) and the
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


@dataclass(frozen=True)
class View:
    """One message as the guard sees it: its plausibility scores, the model its sender runs (its credential's; None:
    unknown), its projected, pooled map warped into the ego's frame with the cells it covers (None: no pose), and
    the log energy per cell of its detail over its own grid (what the texture test compares with)."""

    atypicality: float
    smoothness: float
    model: str | None = None
    warped: np.ndarray | None = None
    covered: np.ndarray | None = None
    texture: float | None = None


class Guard:
    """Judge messages with a :class:`GuardProfile`."""

    def __init__(self, profile: GuardProfile):
        self.profile = profile
        self._whiten = Whitening(profile.plausibility)
        self._basis = np.asarray(profile.basis, dtype=np.float32)
        self._basis_t = np.ascontiguousarray(self._basis.T)  # (C, K), as the projection's product reads it

    def project(self, x: np.ndarray) -> np.ndarray:
        """(K, H // POOL, W // POOL): a (C, H, W) map projected onto the profile's basis and pooled (the two
        commute; projecting first pools K channels instead of C), as the consistency tests compare maps."""
        x = np.ascontiguousarray(_float32(x))
        c, h, w = x.shape
        cells = x.reshape(c, h * w).T @ self._basis_t  # (H W, K): the product laid out as BLAS takes it fastest
        return pooled(np.ascontiguousarray(cells.T).reshape(len(self._basis), h, w))

    def view(self, protocol_bev: np.ndarray, theta: np.ndarray | None = None, model: str | None = None) -> View:
        """The :class:`View` of one message: its (C', H', W') protocol feature, ``theta`` the 2x3 warp into the ego's
        frame (the :func:`message_theta` of the pose its header claims; None: no consistency tests) and ``model``
        the model its credential names."""
        x = np.asarray(protocol_bev)
        if x.ndim != 3 or x.shape[0] != self.profile.channels:
            raise ValueError(
                f"guard: protocol feature of shape {list(x.shape)}, the profile has {self.profile.channels} channels"
            )
        x = _float32(x)  # once, for the plausibility tests and the pooled map alike
        stats, smooth = channel_statistics(x)
        model = model if isinstance(model, str) and model else None
        if theta is None:
            return View(self._whiten(stats), smooth, model)
        small = self.project(x)
        own = _Detail(small, np.ones(small.shape[1:], bool)).values
        warped, covered = warp_map(small, theta)
        return View(self._whiten(stats), smooth, model, warped, covered, _log_energy(own))

    def scores(self, views: list[View], own: np.ndarray | None = None) -> list[Scores]:
        """Every test's score of one frame's messages (their :meth:`view`), with the ego's own protocol feature
        ``own`` (C', H', W'; None: no comparison with the ego's view): each message's witnesses are the others that
        pass the plausibility tests and whose senders run another known model."""
        mine = None if own is None else self.project(own)
        for v in views:
            if mine is not None and v.warped is not None and mine.shape != v.warped.shape:
                raise ValueError(
                    f"guard: the ego's own protocol feature has shape {list(np.shape(own))}, "
                    f"a message pools to {list(v.warped.shape)} (the ego's {list(mine.shape)})"
                )
        plausible = [implausible(v.atypicality, v.smoothness, self.profile) is None for v in views]
        frame = _Frame(views, plausible, mine, self.profile.min_overlap)
        return [frame.scores(i) for i in range(len(views))]

    def decide(self, views: list[View], own: np.ndarray | None = None) -> list[Judgement]:
        """The judgements of one frame's messages (their :meth:`view`): their :meth:`scores` held to the floors of
        their senders' models by :func:`refusal`."""
        out = []
        for v, s in zip(views, self.scores(views, own)):
            floors = self.profile.floors_of(v.model)
            reason = refusal(s, self.profile, floors)
            out.append(Judgement(reason is None, reason, **asdict(s), floors=floors.model_dump()))
        return out

    def judge(
        self,
        protocol_bev: np.ndarray,
        own: np.ndarray | None = None,
        theta: np.ndarray | None = None,
        model: str | None = None,
    ) -> Judgement:
        """Decide on one message alone (no witnesses): its (C', H', W') protocol feature and, for the consistency
        tests, the ego's own protocol feature ``own`` with ``theta``, the 2x3 warp of the message into the ego's
        frame; ``model``: the model its credential names."""
        if own is not None and np.shape(own) != np.shape(protocol_bev):
            raise ValueError(
                f"guard: the ego's own protocol feature has shape {list(np.shape(own))}, "
                f"the message {list(np.shape(protocol_bev))}"
            )
        return self.decide([self.view(protocol_bev, theta, model)], own)[0]


def _log_energy(values: np.ndarray) -> float:
    """log of the mean over cells of a (K, N) detail's squared norm (very negative when it is flat)."""
    n = values.shape[1]
    return math.log(float(np.einsum("kn,kn->", values, values)) / max(n, 1) + 1e-12)


class _Frame:
    """One frame's views as :meth:`Guard.scores` scores them: which pass the plausibility tests, the ego's projected
    view, and what the tests read of them, each computed once when a test first needs it: every message's
    :func:`detail` over the cells it covers, the correlation of every two messages over the cells both cover (the
    same whichever of the two is judged) and every map's :class:`Spectrum`."""

    def __init__(self, views: list[View], plausible: list[bool], mine: np.ndarray | None, min_overlap: float):
        self.views, self.plausible, self.mine, self.min_overlap = views, plausible, mine, min_overlap
        self._details: dict = {}
        self._pairs: dict = {}
        self._spectra: dict = {}
        self._witnesses: dict = {}

    def scores(self, i: int) -> Scores:
        """Message ``i``'s :class:`Scores`."""
        v = self.views[i]
        if v.warped is None:
            return Scores(v.atypicality, v.smoothness)
        overlap = float(v.covered.mean())
        if not self.plausible[i] or overlap < self.min_overlap:
            return Scores(v.atypicality, v.smoothness, overlap=overlap)
        d = self.detail(i)
        texture = None if d is None or v.texture is None else _log_energy(d.values) - v.texture
        agree = None
        if self.mine is not None and d is not None:
            agree = _pearson(detail(self.mine, v.covered), d.values)
        # the witnesses judge only what the ego's view cannot (:func:`refusal`): compared only then
        witness = (
            None if agree is not None else _best_of([self.pair(i, j) for j in self.witnesses(i)], self.min_overlap)
        )
        score = self.registration(i)
        return Scores(v.atypicality, v.smoothness, agree, overlap, witness, score, texture)

    def witnesses(self, i: int) -> list[int]:
        """The messages that may witness message ``i``: plausible, posed, from a sender of another known model; of
        those, the :data:`MAX_WITNESSES` that cover most cells in common with it (the first of equals), so a frame
        costs at most that many comparisons per message."""
        if i not in self._witnesses:
            v = self.views[i]
            candidates = [
                j
                for j, w in enumerate(self.views)
                if j != i and self.plausible[j] and w.model and w.model != v.model and w.warped is not None
            ]
            common = {j: int(np.count_nonzero(v.covered & self.views[j].covered)) for j in candidates}
            self._witnesses[i] = sorted(candidates, key=lambda j: -common[j])[:MAX_WITNESSES]
        return self._witnesses[i]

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

    def registration(self, i: int) -> float | None:
        """Message ``i``'s :func:`registration` against the ego's own view where that can measure it; else the best
        against any one of its witnesses (one that vouches for it is enough; none overrules the ego)."""
        own = None if self.mine is None else registration(self.spectrum(i), [self.spectrum(None)], self.min_overlap)
        if own is not None:
            return own
        scores = [registration(self.spectrum(i), [self.spectrum(j)], self.min_overlap) for j in self.witnesses(i)]
        return max((v for v in scores if v is not None), default=None)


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
