"""The agents of the paper's comparison, as data.

Accuracy (its Table 2): four detection agents added in order, A1, +A2, +A3,
+A4: two LiDAR agents of different encoder families and two camera agents of
different sizes. A1 is the zoo protocol (PointPillars + pyramid fusion): it is
HEAL's base and STAMP's protocol at once, so both methods fuse into the very
same feature space with the very same fusion layer and decoder.

Efficiency (its training-cost figure): ``N >= 6`` heterogeneous agents. The
cost of training depends on the architecture, not on its weights, so the
roster goes past the zoo with size variants (narrower and wider encoders of
the zoo's agents) that are built, untrained, from their architecture.
``width`` multiplies every channel width of every roster encoder: the zoo's
encoders are sized to train on two CPU cores (0.07 to 1.9 GFLOP per CAV),
far below the paper's (PointPillars, SECOND, ResNet-101 / EfficientNet
Lift-Splat-Shoot on real sensors), while the pairs keep the paper's size; a
width of 4 (about 15x the encoder FLOPs, 1 to 29 GFLOP, 0.3 to 22 M parameters; the default of
``stamp bench efficiency``) brings the roster's encoders to the paper's order of parameters.
"""

from __future__ import annotations

import copy
import inspect

from ..models.encoders import ENCODERS
from ..zoo.trainer import architecture_of

__all__ = ["COMPARISON_AGENTS", "EFFICIENCY_ROSTER", "WIDTH_ARGS", "roster_architectures", "variant", "widened"]

COMPARISON_AGENTS = (
    "protocol",  # A1: LiDAR PointPillars, pyramid fusion (HEAL's base, STAMP's protocol)
    "agent1-lidar-voxel-attn-det",  # A2: LiDAR, SECOND-style voxels, attention fusion
    "agent2-camera-lss-pyramid-det",  # A3: four cameras, Lift-Splat-Shoot
    "agent5-camera-lss-small-det",  # A4: four cameras, a smaller Lift-Splat-Shoot
)

# name -> (zoo entry it varies, encoder arguments that replace the entry's)
_VARIANTS = {
    "agent1-lidar-voxel-attn-det@wide": (
        "agent1-lidar-voxel-attn-det",
        {"conv3d_channels": [32, 64], "backbone_channels": [128, 256]},
    ),
    "agent2-camera-lss-pyramid-det@wide": (
        "agent2-camera-lss-pyramid-det",
        {"context_channels": 64, "image_channels": [32, 64, 128], "bev_channels": [64, 128]},
    ),
    "protocol@narrow": ("protocol", {"pillar_channels": 16, "backbone_channels": [16, 32]}),
    "agent1-lidar-voxel-attn-det@narrow": (
        "agent1-lidar-voxel-attn-det",
        {"conv3d_channels": [8, 16], "backbone_channels": [32, 64]},
    ),
}

# A1..A8: the four agents of the accuracy comparison, then the size variants
EFFICIENCY_ROSTER = COMPARISON_AGENTS + tuple(_VARIANTS)


# the channel-width arguments of every encoder family (what ``width`` multiplies)
WIDTH_ARGS = {
    "pointpillars": ("pillar_channels", "backbone_channels"),
    "voxel": ("conv3d_channels", "backbone_channels"),
    "liftsplat": ("context_channels", "image_channels", "bev_channels"),
}


def widened(arch: dict, width: int) -> dict:
    """``arch`` with every channel width of its encoder (given or default) multiplied by ``width``."""
    if width < 1:
        raise ValueError(f"width must be a positive integer, got {width}")
    out = copy.deepcopy(arch)
    if width == 1:
        return out
    enc = out["encoder"]
    if enc["name"] not in WIDTH_ARGS:
        raise ValueError(f"encoder {enc['name']!r}: no width arguments known (known: {', '.join(WIDTH_ARGS)})")
    defaults = inspect.signature(ENCODERS[enc["name"]]).parameters
    args = enc.setdefault("args", {})
    for key in WIDTH_ARGS[enc["name"]]:
        v = args.get(key, defaults[key].default)
        args[key] = int(v) * width if isinstance(v, int) else [int(c) * width for c in v]
    return out


def variant(name: str) -> dict:
    """The architecture of a zoo entry or of a size variant ``ENTRY@SIZE``."""
    if name not in _VARIANTS:
        return architecture_of(name)
    entry, args = _VARIANTS[name]
    arch = copy.deepcopy(architecture_of(entry))
    arch["encoder"]["args"] = {**arch["encoder"].get("args", {}), **args}
    return arch


def roster_architectures(n: int, names=EFFICIENCY_ROSTER, width: int = 1) -> dict[str, dict]:
    """The first ``n`` agents of the efficiency roster with their architectures (encoders ``width`` times as wide;
    the names then end in ``xWIDTH``)."""
    if not 1 <= n <= len(names):
        raise ValueError(f"the efficiency roster has {len(names)} agents; asked for {n}")
    return {(name if width == 1 else f"{name}x{width}"): widened(variant(name), width) for name in names[:n]}
