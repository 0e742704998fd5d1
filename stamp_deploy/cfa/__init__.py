"""Collaborative feature alignment: adapters and reverters (DESIGN.md section 5)."""

from .translator import (
    TRANSLATOR_KINDS,
    AdapterReverterPair,
    AttentionBlock,
    ChannelLayerNorm,
    ConvNeXtBlock,
    FeatureTranslator,
)

__all__ = [
    "TRANSLATOR_KINDS",
    "AdapterReverterPair",
    "AttentionBlock",
    "ChannelLayerNorm",
    "ConvNeXtBlock",
    "FeatureTranslator",
]
