"""BEV encoders: sensor input of a SceneBatch -> (A, C, H, W) features of a FeatureSpec.

Three families, each a small pure-torch ``nn.Module`` built from a target
FeatureSpec plus a few width hyper-parameters:

* ``pointpillars`` — :class:`PointPillarsEncoder` (LiDAR, pillars + 2D FPN);
* ``voxel`` — :class:`VoxelEncoder` (LiDAR, SECOND-style dense voxels + 3D convs);
* ``liftsplat`` — :class:`LiftSplatEncoder` (4 cameras, Lift-Splat-Shoot).

They read only ``points``, ``images``, ``intrinsics``, ``extrinsics`` and
``record_len`` of the batch.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from ...spec import FeatureSpec
from .camera import LiftSplatEncoder, pixels_to_agent
from .pointpillars import PointPillarsEncoder
from .voxel import VoxelEncoder

__all__ = ["ENCODERS", "LiftSplatEncoder", "PointPillarsEncoder", "VoxelEncoder", "build_encoder", "pixels_to_agent"]

ENCODERS: dict[str, type[nn.Module]] = {
    "pointpillars": PointPillarsEncoder,
    "voxel": VoxelEncoder,
    "liftsplat": LiftSplatEncoder,
}


def build_encoder(name: str, spec: FeatureSpec, **kwargs: Any) -> nn.Module:
    """Build the encoder registered as ``name`` for ``spec``."""
    try:
        cls = ENCODERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown encoder {name!r}; known encoders: {', '.join(sorted(ENCODERS))}") from None
    return cls(spec, **kwargs)
