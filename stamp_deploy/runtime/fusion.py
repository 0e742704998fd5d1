"""A vehicle's own fusion layer and decoder in onnxruntime, from an agent pack (no torch).

The input is one scene: the ego's feature first, then every received message
already reverted and warped into the ego's frame (what :meth:`Engine.receive`
returns), agents out of range left out. The output is the head's raw
tensors, by name; decoding them into boxes or maps is the caller's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..atomic import sha256_bytes
from ..pack.agent_manifest import AgentManifest
from ..pack.integrity import require_intact
from ..pack.manifest import PackError
from ..spec import FeatureSpec
from .sessions import ORT_ERRORS, new_session

__all__ = ["FusionDecoderSession"]


class FusionDecoderSession:
    """One agent pack, checked and loaded: ``run(features (N, C, H, W)) -> {output name: array}``."""

    def __init__(
        self,
        pack_dir: str | Path,
        trust: str | Path | None = None,
        optimization: ort.GraphOptimizationLevel = ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    ):
        self.path = Path(pack_dir)
        self.manifest: AgentManifest = require_intact(self.path, trust, agent=True)
        entry = self.manifest.model
        data = (self.path / entry.file).read_bytes()
        if sha256_bytes(data) != entry.sha256:  # the bytes we run are the bytes we checked
            raise PackError(f"{self.path / entry.file}: changed while loading (sha256 mismatch)")
        self.session = new_session(data, optimization=optimization)
        self.output_names = [o.name for o in entry.outputs]

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def feature_spec(self) -> FeatureSpec:
        return self.manifest.agent.feature_spec

    def run(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """Fuse one scene's features (ego first) and decode; raises ValueError naming what does not fit."""
        want = self.manifest.model.input
        where = f"agent pack {self.name}"
        if not isinstance(features, np.ndarray) or features.dtype != np.float32:
            raise ValueError(
                f"{where}: {want.name} must be a float32 array, got "
                f"{features.dtype if isinstance(features, np.ndarray) else type(features).__name__}"
            )
        if features.ndim != 4 or list(features.shape[1:]) != want.shape[1:]:
            raise ValueError(
                f"{where}: {want.name} must have shape [agents, {', '.join(map(str, want.shape[1:]))}], "
                f"got {list(features.shape)}"
            )
        if not 1 <= features.shape[0] <= self.manifest.model.max_agents:
            raise ValueError(
                f"{where}: {features.shape[0]} agents; the graph takes 1 to {self.manifest.model.max_agents}"
            )
        if not np.isfinite(features).all():
            raise ValueError(f"{where}: {want.name} has NaN or infinite values")
        try:
            outputs = self.session.run(None, {want.name: features})
        except ORT_ERRORS as exc:
            raise ValueError(
                f"{where}: onnxruntime failed on {want.name} of shape {list(features.shape)}: {str(exc).strip()[:300]}"
            ) from None
        return dict(zip(self.output_names, outputs))
