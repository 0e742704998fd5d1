"""``stamp bench pack``: pack size at the paper's shapes (sizes are exact, not timed)."""

from __future__ import annotations

import torch

from ..cfa.translator import AdapterReverterPair
from ..spec import FeatureSpec
from .onnx_graph import count_parameters, export_module, fp16_weights

__all__ = ["PAPER_LOCAL", "PAPER_PROTOCOL", "pack_size"]

PAPER_LOCAL = FeatureSpec.square(256, 64, 51.2)  # the paper's agent-1 feature (OPV2V range)
PAPER_PROTOCOL = FeatureSpec.square(64, 128, 51.2)
MIB = 1 << 20


def pack_size(local: FeatureSpec = PAPER_LOCAL, protocol: FeatureSpec = PAPER_PROTOCOL, hidden: int = 64, blocks: int = 3,
              kind: str = "convnext") -> dict:
    """Bytes of the adapter and reverter ONNX files (fp32 and fp16-weight twins) for a pair at these shapes."""
    torch.manual_seed(0)
    pair = AdapterReverterPair(local, protocol, hidden=hidden, blocks=blocks, kind=kind).eval()
    out = {"local": local.to_dict(), "protocol": protocol.to_dict(), "hidden": hidden, "blocks": blocks, "kind": kind,
           "pair_parameters": pair.num_parameters(), "models": {}}
    for role, module, spec in (("adapter", pair.adapter, local), ("reverter", pair.reverter, protocol)):
        g = export_module(module, torch.randn(2, spec.channels, spec.height, spec.width), "in", "out")
        g16 = fp16_weights(g)
        out["models"][role] = {"fp32_bytes": len(g.SerializeToString()), "fp16_bytes": len(g16.SerializeToString()),
                               "stored_parameters": count_parameters(g), "torch_parameters": sum(p.numel() for p in module.parameters())}
    fp32 = sum(m["fp32_bytes"] for m in out["models"].values())
    fp16 = sum(m["fp16_bytes"] for m in out["models"].values())
    out["total"] = {"fp32_bytes": fp32, "fp16_bytes": fp16, "fp32_MiB": fp32 / MIB, "fp16_MiB": fp16 / MIB,
                    "fp32_over_raw_weights": fp32 / (4 * pair.num_parameters()["total"]), "fp16_over_fp32": fp16 / fp32}
    return out
