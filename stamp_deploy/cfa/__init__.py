"""Collaborative feature alignment: adapters and reverters (docs/design.md, sections Adapter and reverter, Fitting losses)."""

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
