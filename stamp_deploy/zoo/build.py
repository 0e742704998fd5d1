"""Build an AgentModel from an architecture description (a zoo definition or card)."""

from __future__ import annotations

from ..models.agent import AgentModel
from ..models.encoders import build_encoder
from ..models.fusion import build_fusion
from ..models.heads import build_head
from ..spec import FeatureSpec

__all__ = ["build_model", "spec_of"]


def spec_of(arch: dict) -> FeatureSpec:
    """The FeatureSpec of an architecture: a FeatureSpec (a zoo definition) or its dict (a card)."""
    fs = arch["feature_spec"]
    if isinstance(fs, FeatureSpec):
        return fs
    return FeatureSpec.from_dict(fs, where="feature_spec")


def build_model(name: str, arch: dict) -> AgentModel:
    """``arch`` holds modality, task, feature_spec, encoder, fusion and head entries."""
    for key in ("modality", "task", "feature_spec", "encoder", "fusion", "head"):
        if key not in arch:
            raise ValueError(f"{name}: architecture has no {key!r} entry")
    spec = spec_of(arch)
    encoder = build_encoder(arch["encoder"]["name"], spec, **arch["encoder"].get("args", {}))
    fusion = build_fusion(arch["fusion"]["name"], spec.channels, **arch["fusion"].get("args", {}))
    head = build_head(arch["head"]["name"], spec, **arch["head"].get("args", {}))
    if arch["head"]["name"] != arch["task"]:
        raise ValueError(f"{name}: head {arch['head']['name']!r} does not solve task {arch['task']!r}")
    return AgentModel(name, arch["modality"], arch["task"], spec, encoder, fusion, head)
