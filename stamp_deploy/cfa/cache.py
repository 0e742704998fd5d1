"""Cached outputs of frozen encoders, so adapter fitting costs the same whatever
the encoder's size (docs/design.md, section Data flow).

A cache holds, for every scene of a split prefix, the BEV features of all its
agents from one model's ``encode``: sharded safetensors (fp16) plus a
manifest recording which model (sha256 of its state), which FeatureSpec and
which data produced it. A manifest that disagrees with the current model or
data marks the cache stale; it is rebuilt, never silently reused, and a cache
of the same model name, split and size left by other weights or other data is
reported (:meth:`FeatureCache.stale`).

One cache serves every fit that uses the same model on the same data (an
agent's cache for all its protocols, a protocol's for all its agents) and
every rank of a torchrun job: ranks encode shards round-robin and hand them
to rank 0, which alone writes shards and manifest; then all ranks read it.
:class:`EncoderFeatures` is the uncached baseline (the encoder runs at every
access), for measuring what the cache saves.
"""

from __future__ import annotations

import glob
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
from .distributed import Ranks

__all__ = ["model_digest", "FeatureCache", "EncoderFeatures", "default_cache_root"]

SHARD_SCENES = 25
CACHE_FORMAT = 1
_WHAT = {
    "model_sha256": "other weights of the model",
    "data": "other data",
    "feature_spec": "another feature spec",
    "format": "another cache format",
    "dtype": "another dtype",
}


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
        self.model_name, self.split = model_name, split
        self.num_scenes = int(num_scenes)
        self._handles: dict[int, object] = {}
        self.build_seconds = 0.0  # spent building in this run (0 when reused)
        self.pass_seconds = 0.0  # one encoder pass over the scenes, as measured when the cache was built
        self.reused = False

    @property
    def manifest_path(self) -> Path:
        return self.dir / "manifest.json"

    def is_complete(self) -> bool:
        return self._complete_manifest() is not None

    def _complete_manifest(self) -> dict | None:
        """The manifest of a complete cache of this identity (None: missing, foreign or incomplete)."""
        if not self.manifest_path.exists():
            return None
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError:
            return None
        if manifest.get("identity") != self.identity:
            return None
        for s in manifest["shards"]:
            path = self.dir / s["file"]
            if not path.exists() or ("bytes" in s and path.stat().st_size != s["bytes"]):
                return None
        return manifest

    def stale(self) -> list[str]:
        """Why each other cache of this model name, split and size does not serve this fit (empty: none there).

        Those caches were made by other weights of the model (retrained) or from
        other data; they are left alone (another job may still use them) and
        never read.
        """
        reasons = []
        for d in sorted(self.dir.parent.glob(glob.escape(f"{self.model_name}-{self.split}-{self.num_scenes}-") + "*")):
            if d == self.dir or not (d / "manifest.json").exists():
                continue
            try:
                other = json.loads((d / "manifest.json").read_text()).get("identity", {})
            except json.JSONDecodeError:
                other = {}
            differs = [_WHAT.get(k, k) for k in self.identity if other.get(k) != self.identity[k]]
            reasons.append(f"{d}: made from {', '.join(differs) or 'another identity'}; not used")
        return reasons

    @torch.no_grad()
    def build(
        self, scenes: Sequence, progress: Callable[[int], None] | None = None, ranks: Ranks | None = None
    ) -> "FeatureCache":
        """Compute (or complete) the cache; a complete, matching one is reused as is.

        With the ``ranks`` of a torchrun job, rank r encodes shards r, r + W, ...
        (W ranks) and rank 0 writes them as they arrive, then the manifest; every
        rank returns once the cache is complete.
        """
        ranks = ranks or Ranks()
        manifest = self._complete_manifest()
        if ranks.broadcast(manifest is not None):
            self.reused = True
            if manifest is None:  # rank 0 found it complete where this rank did not: read it as rank 0 did
                manifest = json.loads(self.manifest_path.read_text())
            self.pass_seconds = float(manifest.get("build_seconds", 0.0))
            if progress:
                progress(self.num_scenes)
            return self
        if ranks.is_main:
            self.dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        self.model.eval()
        starts = list(range(0, self.num_scenes, SHARD_SCENES))
        shard_idx = [list(range(s, min(self.num_scenes, s + SHARD_SCENES))) for s in starts]
        for first in range(0, len(starts), ranks.world_size):  # one round: a shard per rank
            mine = first + ranks.rank
            tensors = None
            if mine < len(starts) and not self._shard_ok(self._shard_path(mine), shard_idx[mine]):
                tensors = {}
                for i in shard_idx[mine]:
                    feats = self.model.encode(collate_scenes([scenes[i]]))
                    tensors[str(i)] = feats.to(torch.float16).cpu().contiguous()
                    if progress and not ranks.distributed:
                        progress(1)
            elif progress and not ranks.distributed and mine < len(starts):
                progress(len(shard_idx[mine]))
            arrived = ranks.gather(tensors)  # [tensors] in a single process; None on ranks other than 0
            if not ranks.is_main:
                continue
            for r, shard in enumerate(arrived):
                sh = first + r
                if shard is not None:
                    with atomic_path(self._shard_path(sh)) as tmp:
                        save_file(
                            shard,
                            str(tmp),
                            metadata={"indices": json.dumps(shard_idx[sh]), "model_sha256": self.digest},
                        )
                if progress and ranks.distributed and sh < len(starts):
                    progress(len(shard_idx[sh]))
        self.build_seconds = self.pass_seconds = time.perf_counter() - t0
        if ranks.is_main:
            shards = [
                {
                    "file": self._shard_path(sh).name,
                    "indices": [idx[0], idx[-1]],
                    "bytes": self._shard_path(sh).stat().st_size,
                }
                for sh, idx in enumerate(shard_idx)
            ]
            write_json(
                self.manifest_path,
                {
                    "identity": self.identity,
                    "shards": shards,
                    "build_seconds": round(self.build_seconds, 2),
                    "built_by_processes": ranks.world_size,
                },
            )
        ranks.barrier()
        return self

    def _shard_path(self, sh: int) -> Path:
        return self.dir / f"shard-{sh:05d}.safetensors"

    def describe(self) -> dict:
        """fit.json's record of this cache."""
        return {"dir": str(self.dir), "reused": self.reused, "model_sha256": self.digest}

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
            self._handles[sh] = safe_open(str(self._shard_path(sh)), framework="pt")
        return self._handles[sh].get_tensor(str(i)).to(torch.float32)


class EncoderFeatures:
    """The uncached baseline: the frozen encoder runs at every access (float32, no rounding to fp16).

    Same interface as a built :class:`FeatureCache`; for data seen once, or to
    measure what the cache saves (``stamp fit-adapter --no-feature-cache``).
    """

    reused = False
    build_seconds = 0.0
    pass_seconds = 0.0  # nothing saved: the encoder passes are inside the fit's own time

    def __init__(self, model, scenes: Sequence):
        self.model = model
        self.scenes = scenes
        self.digest = model_digest(model)

    def build(self, scenes: Sequence | None = None, progress=None, ranks: Ranks | None = None) -> "EncoderFeatures":
        if progress:
            progress(len(self.scenes))
        return self

    def stale(self) -> list[str]:
        """No other caches to report: nothing is cached."""
        return []

    def describe(self) -> dict:
        return {"dir": None, "reused": False, "model_sha256": self.digest}

    def __len__(self) -> int:
        return len(self.scenes)

    @torch.no_grad()
    def __getitem__(self, i: int) -> torch.Tensor:
        self.model.eval()
        return self.model.encode(collate_scenes([self.scenes[i]])).to(torch.float32)
