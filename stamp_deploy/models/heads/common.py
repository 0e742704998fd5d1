"""Small building blocks shared by the task heads."""

from __future__ import annotations

from ...spec import FeatureSpec

__all__ = ["check_fused", "scaled_spec"]


def check_fused(fused, spec: FeatureSpec) -> None:
    if fused.dim() != 4 or tuple(fused.shape[1:]) != spec.shape:
        raise ValueError(f"fused must be (B, {spec.channels}, {spec.height}, {spec.width}); got {tuple(fused.shape)}")


def scaled_spec(spec: FeatureSpec, height: int, width: int, channels: int = 1) -> FeatureSpec:
    """A grid of ``height`` x ``width`` cells over the same metric extent as ``spec``."""
    return FeatureSpec(int(channels), int(height), int(width), *spec.extent)
