"""Cached outputs of frozen encoders, so adapter fitting costs the same whatever
the encoder's size (DESIGN.md section 3).

A cache holds, for every scene of a split prefix, the BEV features of all its
agents from one model's ``encode``: sharded safetensors (fp16) plus a
manifest recording which model (sha256 of its state), which FeatureSpec and
which data produced it. A manifest that disagrees with the current model or
data marks the cache stale; it is rebuilt, never silently reused.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ..atomic import atomic_path, write_json
from ..world.loader import collate_scenes

__all__ = ["model_digest", "FeatureCache", "default_cache_root"]

SHARD_SCENES = 25
CACHE_FORMAT = 1


def default_cache_root() -> Path:
    return Path(os.environ.get("STAMP_CACHE", Path.home() / ".cache" / "stamp" / "features"))


def model_digest(model: torch.nn.Module) -> str:
    """sha256 over the model's state (names, shapes, dtypes, bytes)."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class FeatureCache:
    """Encoder features of the first ``num_scenes`` scenes of a split."""

    def __init__(self, root: str | Path, model, model_name: str, data_id: dict, split: str, num_scenes: int):
        self.model = model
        self.digest = model_digest(model)
        self.identity = {
            "format": CACHE_FORMAT,
            "model": model_name,
            "model_sha256": self.digest,
            "feature_spec": model.feature_spec.to_dict(),
            "data": data_id,
            "split": split,
            "num_scenes": int(num_scenes),
            "dtype": "float16",
        }
        key = hashlib.sha256(json.dumps(self.identity, sort_keys=True).encode()).hexdigest()[:12]
        self.dir = Path(root) / f"{model_name}-{split}-{num_scenes}-{key}"
        self.num_scenes = int(num_scenes)
        self._handles: dict[int, object] = {}
        self.build_seconds = 0.0  # spent building in this run (0 when reused)
        self.pass_seconds = 0.0  # one encoder pass over the scenes, as measured when the cache was built
        self.reused = False

    @property
    def manifest_path(self) -> Path:
        return self.dir / "manifest.json"

    def is_complete(self) -> bool:
        if not self.manifest_path.exists():
            return False
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError:
            return False
        if manifest.get("identity") != self.identity:
            return False
        return all((self.dir / s["file"]).exists() for s in manifest["shards"])

    @torch.no_grad()
    def build(self, scenes: Sequence, progress: Callable[[int], None] | None = None) -> "FeatureCache":
        """Compute (or complete) the cache; a complete, matching one is reused as is."""
        if self.is_complete():
            self.reused = True
            self.pass_seconds = float(json.loads(self.manifest_path.read_text()).get("build_seconds", 0.0))
            if progress:
                progress(self.num_scenes)
            return self
        self.dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        self.model.eval()
        shards = []
        for sh, start in enumerate(range(0, self.num_scenes, SHARD_SCENES)):
            idx = list(range(start, min(self.num_scenes, start + SHARD_SCENES)))
            path = self.dir / f"shard-{sh:05d}.safetensors"
            if not self._shard_ok(path, idx):
                tensors = {}
                for i in idx:
                    feats = self.model.encode(collate_scenes([scenes[i]]))
                    tensors[str(i)] = feats.to(torch.float16).contiguous()
                    if progress:
                        progress(1)
                with atomic_path(path) as tmp:
                    save_file(tensors, str(tmp), metadata={"indices": json.dumps(idx), "model_sha256": self.digest})
            elif progress:
                progress(len(idx))
            shards.append({"file": path.name, "indices": [idx[0], idx[-1]]})
        self.build_seconds = self.pass_seconds = time.perf_counter() - t0
        write_json(self.manifest_path, {"identity": self.identity, "shards": shards, "build_seconds": round(self.build_seconds, 2)})
        return self

    def _shard_ok(self, path: Path, idx: list[int]) -> bool:
        if not path.exists():
            return False
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
            return json.loads(meta.get("indices", "null")) == idx and meta.get("model_sha256") == self.digest
        except Exception:  # truncated or foreign: rebuild the shard
            return False

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, i: int) -> torch.Tensor:
        """(A, C, H, W) float32 features of scene ``i``."""
        if not 0 <= i < self.num_scenes:
            raise IndexError(f"scene {i} not in the cache of {self.num_scenes}")
        sh = i // SHARD_SCENES
        if sh not in self._handles:
            self._handles[sh] = safe_open(str(self.dir / f"shard-{sh:05d}.safetensors"), framework="pt")
        return self._handles[sh].get_tensor(str(i)).to(torch.float32)
