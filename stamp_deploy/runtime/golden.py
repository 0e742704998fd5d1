"""A reduced-precision twin checked on the CPU that runs it: its golden samples, replayed (no torch).

An int8 twin's error depends on the CPU's integer kernels (onnxruntime's
U8S8 kernels on x86 CPUs without VNNI sum pairs of products in int16 and can
saturate), so a twin verified where it was exported is verified again where it
is loaded. The measure is one number per model: the largest absolute
difference between the twin's outputs on the pack's golden inputs and the
recorded fp32 torch outputs, over the largest reference magnitude
(:func:`golden_error`). Export records it with the CPU it was measured on and
a tolerance (:func:`load_tolerance`) in the manifest's ``int8.golden_check``;
the engine measures it again when it loads the twin and refuses the twin (or,
when told to, runs the pack's fp32 models) if it exceeds that tolerance
(docs/formats/pack.md, section int8 twins on the loading CPU).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

__all__ = ["LOAD_MARGIN", "LOAD_FLOOR", "golden_feeds", "golden_error", "load_tolerance"]

# With 7-bit weights (reduce_range) no int16 pair sum saturates, so the integer arithmetic is the same on every x86
# CPU; what may differ is the float rounding of scales and the order of float sums, ~1e-6 of the output. A twin is
# trusted on the loading CPU while its error stays within 10 % (+1e-4) of the error measured at export.
LOAD_MARGIN = 1.1
LOAD_FLOOR = 1e-4


def golden_feeds(golden: Mapping[str, np.ndarray], role: str, input_names: list[str]) -> dict[str, np.ndarray]:
    """The session inputs of a role's golden samples: ``ROLE.input`` for the feature map, ``ROLE.NAME`` for the others."""
    return {
        name: np.ascontiguousarray(golden[f"{role}.input" if i == 0 else f"{role}.{name}"])
        for i, name in enumerate(input_names)
    }


def golden_error(session, golden: Mapping[str, np.ndarray], role: str, input_names: list[str]) -> float:
    """max |twin(golden input) - golden output| / max |golden output|: the twin against the fp32 torch model."""
    out = session.run(None, golden_feeds(golden, role, input_names))[0].astype(np.float64)
    ref = np.asarray(golden[f"{role}.output"], dtype=np.float64)
    return float(np.abs(out - ref).max() / max(float(np.abs(ref).max()), 1e-12))


def load_tolerance(export_error: float) -> float:
    """The largest error a loading CPU may measure for a twin that measured ``export_error`` at export."""
    return export_error * LOAD_MARGIN + LOAD_FLOOR
