"""Pose correction: where a message's content really lies in the ego's frame, estimated from the ego's own view
(numpy only).

A sender's header pose carries its localisation error, and the ego's pose its own; warped by their relative
transform, a message lands off the ego's view by their difference. Both maps live in the group's protocol space, so
the ego can register the message against its own protocol feature, as a pose-graph method registers agents from what
they see rather than from GNSS (CoAlign). :func:`correct_pose` searches every translation of the warped message of
up to :data:`SEARCH_CELLS` cells by the normalised correlation of the two maps' detail (each map less its local
mean, on the cells both cover, the channels projected onto the principal directions of the ego's own map), computed
for all translations at once from their spectra (the guard's :func:`~stamp_deploy.runtime.guard.spectrum`), and
refines the best below a cell by a parabola through its neighbours. The heading is not searched: a rotation about
the sender moves only its far cells, where the two views agree least, and a search over a few degrees made the
heading worse, not better, on validation scenes (docs/results.md, section pose correction).

The correction is bounded (:class:`Bounds`): an optimum at the edge of the search, or beyond the bound, is not a
localisation error but a misregistered message (for the guard's registration test) and is not applied; a correction
that does not raise the correlation by :attr:`Bounds.min_gain` over the claimed pose is not applied either, so a
message already in register is left where its header puts it. The engine
(:meth:`Engine.receive <stamp_deploy.runtime.engine.Engine.receive>`) and the torch evaluation (``stamp eval hetero
--correct``) call this same function on the same protocol maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..spec import FeatureSpec
from .guard import _shifted_correlations, message_theta, spectrum, warp_map

__all__ = ["Bounds", "Correction", "correct_pose", "principal_basis", "BASIS_CHANNELS", "SEARCH_CELLS", "corrector"]

BASIS_CHANNELS = 8  # the principal directions of the ego's map that the maps are compared on
BASIS_CELLS = 4096  # the most cells those directions are computed over
SEARCH_CELLS = 3  # the translations searched, in cells of the protocol grid along either axis


@dataclass(frozen=True)
class Bounds:
    """The largest correction applied, and the least gain in correlation that justifies one.

    ``max_shift_m`` sits inside the search (:data:`SEARCH_CELLS` cells), so an optimum at the search's edge is
    recognised as one beyond the bound. ``min_gain`` keeps a message in register where it is: below it, the peak of
    the correlation is as likely the two views' differences (what each sensor sees) as an offset."""

    max_shift_m: float = 2.5
    min_gain: float = 0.05
    min_overlap: float = 0.1  # the least fraction of the ego's grid the message must cover to be registered


@dataclass(frozen=True)
class Correction:
    """The outcome for one message: ``pose`` the corrected sender pose (the claimed one when not ``applied``),
    ``shift_m`` (x, y) in the ego's frame and ``yaw_deg`` the correction, ``gain`` the correlation it adds, and
    ``reason``: ``"corrected"``, ``"in-register"`` (no correction earns ``min_gain``), ``"beyond-bound"`` (the best
    alignment lies beyond :class:`Bounds`: a misregistered message) or ``"no-overlap"`` (nothing to register on)."""

    pose: tuple
    shift_m: tuple = (0.0, 0.0)
    gain: float = 0.0
    reason: str = "in-register"

    @property
    def applied(self) -> bool:
        return self.reason == "corrected"

    @property
    def size_m(self) -> float:
        return math.hypot(*self.shift_m)


def principal_basis(x: np.ndarray, k: int = BASIS_CHANNELS) -> np.ndarray:
    """(k, C): the ``k`` principal directions of the channels of the (C, H, W) map ``x`` over its cells (over every
    n-th cell of a grid of more than :data:`BASIS_CELLS`, evenly spread, which keeps it a few milliseconds at the
    paper's shapes)."""
    cells = np.asarray(x, np.float32).reshape(x.shape[0], -1)
    cells = cells[:, :: -(-cells.shape[1] // BASIS_CELLS)]
    cells = cells - cells.mean(1, keepdims=True)
    _, vectors = np.linalg.eigh(cells @ cells.T)
    return np.ascontiguousarray(vectors[:, ::-1][:, :k].T).astype(np.float32)


def _project(x: np.ndarray, basis: np.ndarray) -> np.ndarray:
    c, h, w = x.shape
    return (basis @ np.asarray(x, np.float32).reshape(c, h * w)).reshape(len(basis), h, w)


def _peak(c: np.ndarray, ok: np.ndarray, r: int) -> tuple[float, float, float] | None:
    """(the best correlation, its row and column offset refined below a cell) over offsets of at most ``r`` cells
    (``c`` indexed by the offset modulo its size); None where none is defined."""
    h, w = c.shape
    offs = np.arange(-r, r + 1)
    window = np.where(ok[np.ix_(offs % h, offs % w)], c[np.ix_(offs % h, offs % w)], -np.inf)
    i, j = np.unravel_index(int(np.argmax(window)), window.shape)
    best = float(window[i, j])
    if not np.isfinite(best):
        return None
    di = _vertex(window[i - 1, j] if i > 0 else -np.inf, best, window[i + 1, j] if i < 2 * r else -np.inf)
    dj = _vertex(window[i, j - 1] if j > 0 else -np.inf, best, window[i, j + 1] if j < 2 * r else -np.inf)
    return best, offs[i] + di, offs[j] + dj


def _vertex(a: float, b: float, c: float) -> float:
    """The offset from the middle of the vertex of the parabola through (-1, a), (0, b), (1, c); 0 at an edge."""
    if not (np.isfinite(a) and np.isfinite(c)):
        return 0.0
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < -1e-12 else 0.0


class _Registration:
    """The ego's view prepared once for every message of a frame: its map on the principal directions, its spectrum."""

    def __init__(self, own: np.ndarray, spec: FeatureSpec, bounds: Bounds):
        self.spec, self.bounds = spec, bounds
        self.basis = principal_basis(own)
        mine = _project(own, self.basis)
        self.ref = spectrum(mine, np.ones(mine.shape[1:], bool))
        self.cell = ((spec.x_max - spec.x_min) / spec.height, (spec.y_max - spec.y_min) / spec.width)

    def correct(self, protocol_bev: np.ndarray, pose, ego) -> Correction:
        """The :class:`Correction` of one message's claimed ``pose`` against the ego's view from ``ego``."""
        claimed = tuple(float(v) for v in pose)
        small = _project(np.asarray(protocol_bev, np.float32), self.basis)
        warped, covered = warp_map(small, message_theta(pose, ego, self.spec))
        if covered.mean() < self.bounds.min_overlap:
            return Correction(claimed, reason="no-overlap")
        c, ok = _shifted_correlations(self.ref, spectrum(warped, covered), self.bounds.min_overlap)
        peak = _peak(c, ok, SEARCH_CELLS)
        if peak is None or not ok[0, 0]:
            return Correction(claimed, reason="no-overlap")
        score, di, dj = peak
        shift, gain = (di * self.cell[0], dj * self.cell[1]), score - float(c[0, 0])
        if max(abs(di), abs(dj)) >= SEARCH_CELLS - 0.5 or math.hypot(*shift) > self.bounds.max_shift_m:
            return Correction(claimed, shift, gain, "beyond-bound")
        if gain < self.bounds.min_gain:
            return Correction(claimed, shift, gain, "in-register")
        return Correction(_shifted_pose(pose, ego, shift), shift, gain, "corrected")


def _shifted_pose(pose: np.ndarray, ego, shift: tuple) -> tuple:
    """``pose`` moved by ``shift`` (x, y metres in the ego's frame): where its content lies."""
    yaw = math.radians(float(ego[4]))
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.asarray(pose, np.float64).copy()
    p[0] += c * shift[0] - s * shift[1]
    p[1] += s * shift[0] + c * shift[1]
    return tuple(float(v) for v in p)


def correct_pose(
    protocol_bev: np.ndarray,
    pose,
    ego_pose,
    own: np.ndarray,
    spec: FeatureSpec,
    bounds: Bounds | None = None,
) -> Correction:
    """The :class:`Correction` of a message's sender pose: its (C, H, W) protocol feature on grid ``spec``, the
    ``pose`` its header claims, the ego's pose and the ego's own (C, H, W) protocol feature ``own``."""
    return corrector(own, spec, bounds).correct(protocol_bev, pose, ego_pose)


def corrector(own: np.ndarray, spec: FeatureSpec, bounds: Bounds | None = None) -> _Registration:
    """The ego's view prepared once for a frame: ``.correct(protocol_bev, pose, ego_pose)`` per message."""
    own = np.asarray(own, np.float32)
    if own.ndim != 3 or own.shape != tuple(spec.shape):
        raise ValueError(f"pose correction: the ego's protocol feature has shape {list(own.shape)}, want {spec.shape}")
    return _Registration(own, spec, bounds or Bounds())
