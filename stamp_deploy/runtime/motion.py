"""Motion compensation: a message brought forward from its capture time to the ego's frame time (numpy only).

A message shows the world when its sender captured it; by the ego's frame time its sender and the ego have moved
(the warp between their poses at those instants compensates that exactly) and so have the objects in it. At 10 m/s
an object is a protocol cell (1 m) further after 100 ms. The receiver keeps each sender's previous message (a short
history, as CoBEVFlow does; nothing more travels on the wire) and estimates the motion in the sender's map between
the two captures, over about :data:`BASELINE_S` (a longer baseline divides the error of a displacement measured to a
fraction of a cell by more time; docs/results.md, section motion compensation, has what each baseline measured):

1. the previous map is warped into the sender's current frame by the two poses its headers carry;
2. at every cell, the displacement of up to :data:`MAX_SPEED_MS` times the interval that best matches the current
   map's detail (each map less its local mean) with the previous map's over a :data:`WINDOW_CELLS` box, refined
   below a cell by a parabola; a cell moves only where its content stands out (:data:`MIN_CONTRAST` over the map's
   median energy) and the match beats no motion by :data:`MIN_GAIN`: the static world stays where it is;
3. the moving cells are carried forward by their velocity times the message's age (forward splatting to the
   nearest cells); the cells they leave take the local mean of the static cells around them.

:func:`compensate` is what the engine (:meth:`Engine.receive <stamp_deploy.runtime.engine.Engine.receive>`) and the
torch evaluation (``stamp eval hetero --latency``) run on the same protocol maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..spec import FeatureSpec
from .alignment import _project, principal_basis
from .guard import _box_sum, _Detail, message_theta, warp_map

__all__ = [
    "Flow",
    "estimate_flow",
    "extrapolate",
    "compensate",
    "earlier",
    "MAX_SPEED_MS",
    "MAX_GAP_S",
    "MAX_AGE_S",
    "BASELINE_S",
]

MAX_SPEED_MS = 20.0  # the fastest an object is followed, metres per second
BASELINE_S = 0.2  # the interval the motion is best estimated over: of a sender's earlier messages, the nearest to it
MAX_GAP_S = 0.35  # the longest interval between a sender's two messages that motion is estimated over
MAX_AGE_S = 0.6  # the oldest message brought forward (an engine without a freshness window may be handed older)
WINDOW_CELLS = 7  # the box a cell's match is scored over
MIN_CONTRAST = 4.0  # a cell moves only where its detail energy is this many times the map's median
MIN_GAIN = 0.05  # ... and its best match beats no motion by this much correlation


@dataclass(frozen=True)
class Flow:
    """The motion in a sender's map: ``velocity`` (2, H, W) in cells per second along rows and columns, zero where
    nothing moves, and ``moving`` (H, W) the cells that move."""

    velocity: np.ndarray
    moving: np.ndarray


def _detail(x: np.ndarray, covered: np.ndarray) -> np.ndarray:
    return _Detail(x, covered).on_grid()


def _shift(x: np.ndarray, di: int, dj: int) -> np.ndarray:
    """``x`` (..., H, W) moved by (di, dj) cells, zero where it moved from outside: out[i, j] = x[i - di, j - dj]."""
    out = np.zeros_like(x)
    h, w = x.shape[-2:]
    out[..., max(di, 0) : h + min(di, 0), max(dj, 0) : w + min(dj, 0)] = x[
        ..., max(-di, 0) : h + min(-di, 0), max(-dj, 0) : w + min(-dj, 0)
    ]
    return out


def estimate_flow(
    previous: np.ndarray, current: np.ndarray, previous_pose, current_pose, spec: FeatureSpec, interval_s: float
) -> Flow:
    """The :class:`Flow` of a sender's map between two of its (C, H, W) protocol features on grid ``spec``, captured
    ``interval_s`` apart at the poses their headers carry."""
    basis = principal_basis(current)
    cur, prev = _project(current, basis), _project(previous, basis)
    prev, covered = warp_map(prev, message_theta(previous_pose, current_pose, spec))
    dc, dp = _detail(cur, np.ones(covered.shape, bool)), _detail(prev, covered)
    cell = (spec.x_max - spec.x_min) / spec.height
    r = max(1, math.ceil(MAX_SPEED_MS * interval_s / cell))
    k = WINDOW_CELLS
    energy_c = _box_sum(np.einsum("chw,chw->hw", dc, dc), k)
    offsets = [(di, dj) for di in range(-r, r + 1) for dj in range(-r, r + 1)]
    scores = np.empty((len(offsets), *cur.shape[1:]), np.float32)
    for n, (di, dj) in enumerate(offsets):
        moved = _shift(dp, di, dj)
        num = _box_sum(np.einsum("chw,chw->hw", dc, moved), k)
        den = np.sqrt(energy_c * _box_sum(np.einsum("chw,chw->hw", moved, moved), k))
        scores[n] = np.where(den > 1e-9, num / np.maximum(den, 1e-9), -1.0)
    best = np.argmax(scores, axis=0)
    top = np.take_along_axis(scores, best[None], 0)[0]
    still = scores[offsets.index((0, 0))]
    energy = np.einsum("chw,chw->hw", dc, dc)
    moving = (top - still >= MIN_GAIN) & (energy >= MIN_CONTRAST * max(float(np.median(energy)), 1e-12)) & covered
    grid = np.array(offsets, np.float32)[best]  # (H, W, 2)
    sub = _refine(scores, best, r)
    velocity = np.where(moving[None], np.moveaxis(grid + sub, -1, 0) / interval_s, 0.0).astype(np.float32)
    return Flow(velocity, moving)


def _refine(scores: np.ndarray, best: np.ndarray, r: int) -> np.ndarray:
    """(H, W, 2): each cell's best offset refined below a cell, a parabola through its neighbours along each axis."""
    side = 2 * r + 1
    cube = scores.reshape(side, side, *scores.shape[1:])
    bi, bj = best // side, best % side
    rows, cols = np.indices(best.shape)
    out = np.zeros((*best.shape, 2), np.float32)
    for axis, idx in ((0, bi), (1, bj)):
        lo, hi = np.clip(idx - 1, 0, side - 1), np.clip(idx + 1, 0, side - 1)
        if axis == 0:
            a, b, c = cube[lo, bj, rows, cols], cube[bi, bj, rows, cols], cube[hi, bj, rows, cols]
        else:
            a, b, c = cube[bi, lo, rows, cols], cube[bi, bj, rows, cols], cube[bi, hi, rows, cols]
        den = a - 2 * b + c
        inner = (idx > 0) & (idx < side - 1) & (den < -1e-9)
        out[..., axis] = np.where(inner, np.clip(0.5 * (a - c) / np.where(inner, den, -1.0), -0.5, 0.5), 0.0)
    return out


def extrapolate(current: np.ndarray, flow: Flow, age_s: float) -> np.ndarray:
    """The (C, H, W) map ``current`` as it would be ``age_s`` seconds later: its moving cells carried forward by
    their velocity (each to the nearest cell it lands on; where several land on one cell, the one that moved least
    is kept), the cells they leave filled with the local mean of the static cells around them."""
    x = np.asarray(current, np.float32)
    if not flow.moving.any() or age_s <= 0:
        return x
    c, h, w = x.shape
    src_i, src_j = np.nonzero(flow.moving)
    dst_i = np.rint(src_i + flow.velocity[0, src_i, src_j] * age_s).astype(np.int64)
    dst_j = np.rint(src_j + flow.velocity[1, src_i, src_j] * age_s).astype(np.int64)
    static = (~flow.moving).astype(np.float32)
    k = 2 * WINDOW_CELLS + 1
    counts = _box_sum(static, k)
    background = np.stack([_box_sum(ch * static, k) for ch in x]) / np.maximum(counts, 1.0)
    out = x.copy()
    out[:, src_i, src_j] = background[:, src_i, src_j]
    inside = (dst_i >= 0) & (dst_i < h) & (dst_j >= 0) & (dst_j < w)
    order = np.argsort(-np.hypot(dst_i - src_i, dst_j - src_j)[inside], kind="stable")
    si, sj, di, dj = (a[inside][order] for a in (src_i, src_j, dst_i, dst_j))
    out[:, di, dj] = x[:, si, sj]
    return out


def compensate(
    current: np.ndarray,
    current_pose,
    current_time: float,
    previous: tuple | None,
    at: float,
    spec: FeatureSpec,
) -> tuple[np.ndarray, Flow | None]:
    """(the sender's (C, H, W) protocol feature ``current``, captured at ``current_time``, brought forward to the
    ego's frame time ``at``; its :class:`Flow`, None when not estimated): ``previous`` is the same sender's earlier
    message (protocol feature, pose, capture time) or None. Without one, captured more than :data:`MAX_GAP_S`
    earlier, or with ``at`` not after the capture or more than :data:`MAX_AGE_S` after it, the map is returned as
    it is."""
    if previous is None:
        return np.asarray(current, np.float32), None
    feature, pose, time_s = previous
    gap, age = current_time - time_s, at - current_time
    if not (0 < gap <= MAX_GAP_S) or not (0 < age <= MAX_AGE_S):
        return np.asarray(current, np.float32), None
    flow = estimate_flow(feature, current, pose, current_pose, spec, gap)
    return extrapolate(current, flow, age), flow


def earlier(messages, current_time: float) -> tuple | None:
    """Of a sender's remembered messages ((feature, pose, capture time) each), the one to estimate motion from for
    its message captured at ``current_time``: captured before it, at most :data:`MAX_GAP_S` before, and the nearest
    to :data:`BASELINE_S` before (the later of equals); None without one."""
    usable = [m for m in messages if 0 < current_time - m[2] <= MAX_GAP_S]
    return min(usable, key=lambda m: (abs(current_time - m[2] - BASELINE_S), -m[2]), default=None)
