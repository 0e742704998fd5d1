"""What the zoo publishes, declared as data: architecture, FeatureSpec, task and
training recipe of every entry. ``stamp zoo train NAME`` turns a definition
into weights and a card with measured metrics; nothing here is a measurement.

The four agents mirror the paper's task- and model-agnostic setting (its
Table 3): (1) LiDAR, a second encoder family, attention fusion, detection;
(2) camera, pyramid fusion, detection; (3) LiDAR PointPillars, pyramid
fusion, static segmentation; (4) LiDAR PointPillars, pyramid fusion, dynamic
segmentation. The protocol is a LiDAR PointPillars + pyramid + detection
model whose BEV feature is the published protocol space. ``protocol-c16`` is
the same model compressed to 16 channels (the paper's channel ablation): a
second, cheaper protocol space (4x less to transmit), so that an agent can
belong to two collaboration groups with one pair for each.

``agent5-camera-lss-small-det`` is a second camera detector of another size
(a narrower Lift-Splat-Shoot, a quarter of agent 2's encoder parameters, a
16x32x32 feature): with the protocol (LiDAR PointPillars), agent 1 (LiDAR
voxels) and agent 2 (camera) it makes the paper's detection-only comparison
of its Table 2 (:mod:`stamp_deploy.baselines`): two LiDAR agents of
different encoder families, two camera agents of different sizes.
"""

from __future__ import annotations

from ..spec import FeatureSpec

HALF_EXTENT = 32.0  # metres: every zoo feature map is a square grid over 64 m x 64 m centred on the agent

# Zoo entries that exist only for the detection comparison (``stamp bench accuracy``): left out of
# the default heterogeneous setting of ``stamp demo`` and ``stamp eval hetero`` (the paper's Table 3:
# agents 1-4, four tasks and modalities).
COMPARISON_ONLY = ("agent5-camera-lss-small-det",)

DEFINITIONS: dict[str, dict] = {
    "protocol": {
        "kind": "protocol",
        "modality": "lidar",
        "task": "detection",
        "description": "Published protocol model: PointPillars + pyramid fusion + centre-based detection.",
        "protocol": {"id": "stamp-sim", "version": "1.0"},
        "feature_spec": FeatureSpec.square(64, 64, HALF_EXTENT),
        "encoder": {"name": "pointpillars", "args": {"pillar_channels": 32, "backbone_channels": [32, 64]}},
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "detection", "args": {}},
    },
    "protocol-c16": {
        "kind": "protocol",
        "modality": "lidar",
        "task": "detection",
        "description": "Compressed protocol: the protocol's architecture with a 16-channel BEV feature (4x less to send).",
        "protocol": {"id": "stamp-sim-c16", "version": "1.0"},
        "feature_spec": FeatureSpec.square(16, 64, HALF_EXTENT),
        "encoder": {"name": "pointpillars", "args": {"pillar_channels": 32, "backbone_channels": [32, 64]}},
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "detection", "args": {}},
    },
    "agent1-lidar-voxel-attn-det": {
        "kind": "agent",
        "modality": "lidar",
        "task": "detection",
        "description": "LiDAR, SECOND-style dense voxel encoder, per-location attention fusion, detection.",
        "feature_spec": FeatureSpec.square(128, 32, HALF_EXTENT),
        "encoder": {"name": "voxel", "args": {}},
        "fusion": {"name": "attention", "args": {}},
        "head": {"name": "detection", "args": {}},
    },
    "agent2-camera-lss-pyramid-det": {
        "kind": "agent",
        "modality": "camera",
        "task": "detection",
        "description": "Four cameras, Lift-Splat-Shoot encoder, pyramid fusion, detection.",
        "feature_spec": FeatureSpec.square(32, 64, HALF_EXTENT),
        "encoder": {"name": "liftsplat", "args": {}},
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "detection", "args": {}},
    },
    "agent3-lidar-pillars-pyramid-static": {
        "kind": "agent",
        "modality": "lidar",
        "task": "static_seg",
        "description": "LiDAR, PointPillars, pyramid fusion, static BEV segmentation (road, lane).",
        "feature_spec": FeatureSpec.square(48, 64, HALF_EXTENT),
        "encoder": {"name": "pointpillars", "args": {"pillar_channels": 32, "backbone_channels": [32, 64]}},
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "static_seg", "args": {"label_scale": 2, "class_weights": [1.0, 1.0, 4.0]}},
    },
    "agent4-lidar-pillars-pyramid-dynamic": {
        "kind": "agent",
        "modality": "lidar",
        "task": "dynamic_seg",
        "description": "LiDAR, PointPillars, pyramid fusion, dynamic BEV segmentation (vehicle).",
        "feature_spec": FeatureSpec.square(96, 32, HALF_EXTENT),
        "encoder": {
            "name": "pointpillars",
            "args": {"pillar_channels": 32, "backbone_channels": [32, 64], "pillar_factor": 2},
        },
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "dynamic_seg", "args": {"label_scale": 2, "class_weights": [1.0, 2.0]}},
    },
    "agent5-camera-lss-small-det": {
        "kind": "agent",
        "modality": "camera",
        "task": "detection",
        "description": "Four cameras, a small Lift-Splat-Shoot encoder (narrow image and BEV nets), pyramid fusion, detection.",
        "feature_spec": FeatureSpec.square(16, 32, HALF_EXTENT),
        "encoder": {
            "name": "liftsplat",
            "args": {"depth_bins": 24, "context_channels": 16, "image_channels": [8, 16, 32], "bev_channels": [16, 32]},
        },
        "fusion": {"name": "pyramid", "args": {}},
        "head": {"name": "detection", "args": {}},
    },
}
