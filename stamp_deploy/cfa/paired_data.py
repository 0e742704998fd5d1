"""The paired data of a fit: the same scenes seen by the agent's and the protocol's modality.

Two sources:

* the simulated world (default): the ``train`` and ``val`` splits of the
  default world's dataset under ``--root``, generated on demand (by rank 0 in
  a torchrun job); identified by the world digest and dataset seed;
* an OPV2V-layout folder (``--opv2v PATH``, read by
  :mod:`stamp_deploy.world.opv2v`): its ``train`` split and its ``validate``
  split (OPV2V's name) or ``val``; the first N frames of each, read lazily.
  Hundreds of GB are not hashed on every fit: a split is identified by the
  sha256 of every used file's relative path, size and modification time, so an
  edited, added or replaced frame makes the feature caches stale.

The fitting steps need only poses and labels, so OPV2V frames are re-read
without their camera images there (the encoders see them once, when the
feature caches are built).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

from ..world.dataset import first_scenes
from ..world.opv2v import MAP_FILE, OPV2VDataset, OPV2VFormatError
from ..world.simulate import WorldConfig
from .distributed import Ranks

__all__ = ["PairedData", "data_identity", "load_paired_data", "OPV2V_VAL_SPLITS"]

OPV2V_VAL_SPLITS = ("validate", "val")


@dataclass
class PairedData:
    train: Sequence  # scenes as the encoders need them
    val: Sequence
    train_labels: Sequence  # the same scenes for the fitting steps (poses and labels)
    val_labels: Sequence
    identity: dict  # fit.json's "data"
    cache_ids: dict  # split -> the data identity the split's feature caches record


class _Prefix(Sequence):
    """The first ``n`` items of a sequence, read on access."""

    def __init__(self, source: Sequence, n: int):
        self.source, self.n = source, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self.n))]
        if not -self.n <= i < self.n:
            raise IndexError(f"scene {i} out of range for {self.n}")
        return self.source[i % self.n]


def _simulated_identity(seed: int, train_samples: int, val_samples: int) -> dict:
    return {
        "world_digest": WorldConfig().digest(),
        "dataset_seed": seed,
        "train_samples": train_samples,
        "val_samples": val_samples,
    }


def _opv2v_splits(root: Path) -> tuple[str, str]:
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such OPV2V folder")
    val = next((s for s in OPV2V_VAL_SPLITS if (root / s).is_dir()), None)
    if not (root / "train").is_dir() or val is None:
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise OPV2VFormatError(
            f"{root}: fitting reads the OPV2V splits train/ and validate/ (or val/); found {found or 'no folders'}"
        )
    return "train", val


def _frames_sha256(root: Path, split: str, frames: list[tuple[str, str]]) -> str:
    h = hashlib.sha256()
    for scenario, ts in frames:
        sdir = root / split / scenario
        files = sorted({*sdir.glob(f"*/{ts}.*"), *sdir.glob(f"*/{ts}_*")}) + [sdir / MAP_FILE]
        for f in files:
            if f.exists():
                st = f.stat()
                h.update(f"{f.relative_to(root).as_posix()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _opv2v(
    path: str | Path, train_samples: int, val_samples: int, with_datasets: bool = False
) -> tuple[dict, dict, dict]:
    """(fit.json identity, cache ids, datasets) of an OPV2V folder; datasets is empty unless ``with_datasets``."""
    root = Path(path)
    splits = _opv2v_splits(root)
    identity = {"source": "opv2v", "root": str(root.resolve())}
    cache_ids, datasets = {}, {}
    for key, split, want in (("train", splits[0], train_samples), ("val", splits[1], val_samples)):
        ds = OPV2VDataset(root, split)
        n = min(want, len(ds))
        if n == 0:
            raise OPV2VFormatError(f"{root / split}: no frames to fit on")
        digest = _frames_sha256(root, split, ds.frames[:n])
        identity.update({f"{key}_split": split, f"{key}_samples": n, f"{key}_sha256": digest})
        cache_ids[key] = {"source": "opv2v", "split": split, "frames_sha256": digest}
        if with_datasets:
            datasets[key] = (ds, OPV2VDataset(root, split, load_images=False), n)
    return identity, cache_ids, datasets


def data_identity(opv2v: str | Path | None, seed: int, train_samples: int, val_samples: int) -> dict:
    """What fit.json records as its ``data`` for this source and size, without generating anything."""
    if opv2v is not None:
        return _opv2v(opv2v, train_samples, val_samples)[0]
    return _simulated_identity(seed, train_samples, val_samples)


def load_paired_data(
    opv2v: str | Path | None,
    root,
    seed: int,
    train_samples: int,
    val_samples: int,
    ranks: Ranks | None = None,
    stage=None,
) -> PairedData:
    """The fit's scenes; simulated ones are generated first when missing (rank 0 writes, the others wait)."""
    ranks = ranks or Ranks()
    if opv2v is not None:
        identity, cache_ids, ds = _opv2v(opv2v, train_samples, val_samples, with_datasets=True)
        (tr, tr_labels, n_tr), (va, va_labels, n_va) = ds["train"], ds["val"]
        return PairedData(
            _Prefix(tr, n_tr),
            _Prefix(va, n_va),
            _Prefix(tr_labels, n_tr),
            _Prefix(va_labels, n_va),
            identity,
            cache_ids,
        )
    stage = stage or (lambda desc, total: nullcontext(lambda n=1, info=None: None))
    if ranks.is_main:
        with stage("simulating scenes", train_samples + val_samples) as advance:
            train = first_scenes("train", train_samples, root, seed, progress=advance)
            val = first_scenes("val", val_samples, root, seed, progress=advance)
    ranks.barrier()
    if not ranks.is_main:  # rank 0 has generated them
        train = first_scenes("train", train_samples, root, seed, generate=False)
        val = first_scenes("val", val_samples, root, seed, generate=False)
    identity = _simulated_identity(seed, len(train), len(val))
    data_id = {"world_digest": identity["world_digest"], "dataset_seed": identity["dataset_seed"]}
    return PairedData(train, val, train, val, identity, {"train": data_id, "val": data_id})
