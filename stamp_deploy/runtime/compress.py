"""Choosing a message's encoding under a byte budget (numpy only, no torch).

A sender asks for a codec (:mod:`stamp_deploy.runtime.codecs`) and, optionally,
a byte budget per message. The densest encoding that fits is sent:

* a dense codec (``fp32``, ``fp16``, ``int8``) that fits is sent as it is; one
  that does not becomes its sparse form;
* a sparse codec sends every cell densely when the dense form fits, else the
  most *salient* cells that fit: the threshold on the saliency score is raised
  until the message fits the budget (within a cell of the most that fit);
* ``auto`` tries ``fp32``, ``fp16``, ``int8`` and then ``sparse-int8``.

A cell's saliency is the sender's confidence map when it gives one (any grid,
sampled nearest-neighbour onto the protocol grid), else the L2 norm over
channels of the cell's deviation from the *fill*, the per-channel median of
the map (over an even subsample of at most 2048 cells): the value every unsent cell decodes to. (The protocol features of
the zoo have a background of norm ~2 rather than zeros, so the raw feature
norm would rank the background, not the content; with a zero fill the two are
the same.) Without a budget, a sparse codec sends the cells whose saliency
exceeds ``threshold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .codecs import NAMES, background, get_codec, message_size, select_cells
from .message import Encoder, Message, MessageError, header_of

__all__ = ["Encoding", "compress", "CHOICES", "saliency"]

CHOICES = (*NAMES, "auto")


@dataclass(frozen=True)
class Encoding:
    """What the sender chose for one message."""

    requested: str
    codec: str
    cells: int
    total_cells: int
    bytes: int
    header_bytes: int
    budget: int | None = None
    threshold: float | None = None  # lowest saliency sent (sparse codecs)
    score: str | None = None  # "deviation" or "confidence" (sparse codecs)

    @property
    def density(self) -> float:
        return self.cells / self.total_cells

    def describe(self) -> str:
        text = f"{self.codec}: {self.cells}/{self.total_cells} cells ({100 * self.density:.1f} %), {self.bytes:,} bytes"
        if self.threshold is not None:
            text += f", {self.score} > {self.threshold:.3g}" if self.score else ""
        if self.budget is not None:
            text += f" (budget {self.budget:,})"
        return text + (f"; asked for {self.requested}" if self.requested != self.codec else "")


def saliency(feature: np.ndarray, fill: np.ndarray, confidence: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """(H, W) saliency of each cell of a (1, C, H, W) feature, and its kind."""
    _, c, h, w = feature.shape
    if confidence is not None:
        conf = np.asarray(confidence, np.float64)
        if conf.ndim != 2 or not conf.size or not np.isfinite(conf).all():
            raise MessageError(f"confidence must be a finite (H, W) map, got {conf.dtype} {conf.shape}")
        rows = ((np.arange(h) + 0.5) * conf.shape[0] / h).astype(int)
        cols = ((np.arange(w) + 0.5) * conf.shape[1] / w).astype(int)
        return conf[rows][:, cols], "confidence"
    dev = feature[0].astype(np.float32, copy=False) - fill.astype(np.float32)[:, None, None]
    return np.sqrt(np.einsum("chw,chw->hw", dev, dev)).astype(np.float64), "deviation"


def _sparse(
    enc: Encoder, requested: str, name: str, budget: int | None, threshold: float | None, confidence
) -> tuple[bytes, Encoding]:
    codec = get_codec(name)
    f = enc.feature
    _, c, h, w = f.shape
    total = h * w
    if budget is not None and threshold is None and message_size(codec.dense, f.shape) < budget:  # else it cannot fit
        dense = enc.encode(codec.dense)
        if len(dense) <= budget:
            return dense, Encoding(requested, codec.dense.name, total, total, len(dense), _header(dense), budget)
    fill = background(f)
    score, kind = saliency(f, fill, confidence)
    if budget is None:
        if threshold is None:
            raise MessageError(f"codec {name} needs a byte budget or a saliency threshold")
        idx, low = select_cells(score, threshold=threshold)
        wire = enc.encode(codec, cells=idx, fill=fill)
        return wire, Encoding(requested, name, int(idx.size), total, len(wire), _header(wire), None, low, kind)
    empty = enc.encode(codec, cells=np.zeros(0, np.int64), fill=fill)
    if len(empty) > budget:
        raise MessageError(
            f"a budget of {budget:,} bytes is smaller than the smallest {name} message here ({len(empty):,} bytes: "
            "header and per-channel numbers)"
        )
    per_cell = message_size(codec, f.shape, cells=1)
    n = min(total, (budget - len(empty)) // per_cell)
    if threshold is not None:
        n = min(n, int((score > threshold).sum()))
    order = np.argsort(-score.ravel(), kind="stable")
    while True:
        idx, low = select_cells(score, count=n, order=order)
        wire = enc.encode(codec, cells=idx, fill=fill)
        if len(wire) <= budget or n == 0:
            break
        n = max(0, n - math.ceil((len(wire) - budget) / per_cell))  # the header grew (cell count, scales)
    return wire, Encoding(requested, name, int(idx.size), total, len(wire), _header(wire), budget, low, kind)


def compress(
    msg: Message,
    codec: str = "fp16",
    budget: int | None = None,
    threshold: float | None = None,
    confidence: np.ndarray | None = None,
) -> tuple[bytes, Encoding]:
    """The wire bytes of ``msg`` in the densest encoding of ``codec`` that fits ``budget`` bytes, and what was chosen."""
    if codec not in CHOICES:
        raise MessageError(f"unknown codec {codec!r}: expected one of {', '.join(CHOICES)}")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget <= 0):
        raise MessageError(f"budget must be a positive number of bytes, got {budget!r}")
    if threshold is not None and not math.isfinite(threshold):
        raise MessageError(f"threshold must be finite, got {threshold!r}")
    enc = Encoder(msg)
    if codec == "auto":
        if budget is None:
            raise MessageError("codec auto needs a byte budget")
        for name in ("fp32", "fp16", "int8"):
            if message_size(get_codec(name), enc.feature.shape) < budget:
                wire = enc.encode(name)
                if len(wire) <= budget:
                    return wire, _dense("auto", name, wire, budget)
        return _sparse(enc, "auto", "sparse-int8", budget, threshold, confidence)
    c = get_codec(codec)
    if c.sparse:
        return _sparse(enc, codec, codec, budget, threshold, confidence)
    if budget is None and (threshold is not None or confidence is not None):
        raise MessageError(
            f"codec {codec} sends every cell; a threshold or confidence map needs a sparse codec or a budget"
        )
    wire = enc.encode(c)
    if budget is None or len(wire) <= budget:
        return wire, _dense(codec, codec, wire, budget)
    return _sparse(enc, codec, c.as_sparse.name, budget, threshold, confidence)


def _header(wire: bytes) -> int:
    return header_of(wire)["header_bytes"]


def _dense(requested: str, name: str, wire: bytes, budget: int | None) -> Encoding:
    h = header_of(wire)
    return Encoding(requested, name, h["cells"], h["total_cells"], len(wire), h["header_bytes"], budget)
