"""Fusion layers U: ``forward(x (A, C, H, W), record_len (B,)) -> (B, C, H, W)``.

``record_len=None``: ``x`` is one scene, ego first (the form exported to ONNX).

``x`` holds, scene after scene, every agent's feature already warped into its
scene's ego frame (ego first). All-zero feature vectors (a neighbour's
uncovered area after warping, or an agent dropped by the caller) are treated
as absent and never dilute the ego.

* ``"max"`` — :class:`MaxFusion`, element-wise max (no parameters);
* ``"attention"`` — :class:`AttentionFusion`, per-location scaled dot-product
  attention across agents (OPV2V AttFuse), optional learned projections;
* ``"pyramid"`` — :class:`PyramidFusion`, HEAL-style multi-scale
  occupancy-weighted fusion; :func:`occupancy_loss` supervises its
  ``last_occupancy`` logits.
"""

from __future__ import annotations

from torch import nn

from .attention import AttentionFusion
from .common import group_by_scene, nonzero_mask
from .max import MaxFusion
from .pyramid import PyramidFusion, occupancy_loss

__all__ = [
    "FUSIONS",
    "AttentionFusion",
    "MaxFusion",
    "PyramidFusion",
    "build_fusion",
    "group_by_scene",
    "nonzero_mask",
    "occupancy_loss",
]

FUSIONS: dict[str, type[nn.Module]] = {
    "max": MaxFusion,
    "attention": AttentionFusion,
    "pyramid": PyramidFusion,
}


def build_fusion(name: str, channels: int, **kw) -> nn.Module:
    """Instantiate the fusion layer registered as ``name`` for ``channels``-channel features."""
    try:
        cls = FUSIONS[name]
    except KeyError:
        raise ValueError(f"unknown fusion {name!r}; choose one of {', '.join(sorted(FUSIONS))}") from None
    return cls(channels, **kw)
