"""Generated datasets of the simulated world as safetensors shards (numpy only;
the torch Dataset and collate live in :mod:`stamp_deploy.world.loader`).

Layout of a dataset folder (one per world configuration)::

    ROOT/<config digest>/world.json             the WorldConfig and seed
    ROOT/<config digest>/<split>/index.json     sample count, shard list with sha256
    ROOT/<config digest>/<split>/shard-00000.safetensors

Every sample's seed is derived from (dataset seed, split, index), so splits are
disjoint and any sample can be regenerated alone, whatever the worker count.
Shards are written atomically and a rerun skips shards that are complete, so
an interrupted ``stamp world generate`` resumes where it stopped.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from ..atomic import atomic_path, sha256_file, write_text
from .sample import AgentFrame, RoadMap, Scene
from .simulate import WorldConfig, simulate_scene

__all__ = [
    "SPLITS",
    "SPLIT_SIZES",
    "DatasetError",
    "sample_seed",
    "default_root",
    "dataset_dir",
    "default_dataset",
    "generate_split",
    "SceneShards",
    "first_scenes",
]

SPLITS = {"train": 0, "val": 1, "test": 2}
SPLIT_SIZES = {"train": 800, "val": 100, "test": 200}  # each split's standard size (`stamp world generate`'s defaults)
SHARD_SIZE = 50
FORMAT_VERSION = 1


class DatasetError(RuntimeError):
    """A dataset folder is missing, incomplete or inconsistent."""


def default_root() -> Path:
    """``$STAMP_DATA`` or ``~/.cache/stamp/world``."""
    return Path(os.environ.get("STAMP_DATA", Path.home() / ".cache" / "stamp" / "world"))


def dataset_dir(root: str | Path, cfg: WorldConfig, seed: int) -> Path:
    return Path(root) / f"{cfg.digest()}-s{seed}"


def default_dataset(root: str | Path | None = None, seed: int = 0) -> Path:
    """The dataset folder of the default world configuration under ``root`` (default :func:`default_root`)."""
    from .simulate import WorldConfig

    return dataset_dir(root or default_root(), WorldConfig(), seed)


def sample_seed(seed: int, split: str, index: int) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    return int(np.random.SeedSequence([int(seed), SPLITS[split], int(index)]).generate_state(1)[0])


# -- shard (de)serialisation ---------------------------------------------------


def _scene_tensors(i: int, s: Scene) -> dict[str, np.ndarray]:
    t = {
        f"{i}.vehicles": s.vehicles,
        f"{i}.vehicle_ids": s.vehicle_ids,
        f"{i}.roads": s.road_map.roads,
        f"{i}.lanes": s.road_map.lanes,
        f"{i}.buildings": s.road_map.buildings,
    }
    for k, a in enumerate(s.agents):
        p = f"{i}.{k}."
        t[p + "pose"] = a.lidar_pose
        t[p + "lidar"] = a.lidar
        t[p + "images"] = a.camera_images
        t[p + "intrinsics"] = a.camera_intrinsics
        t[p + "extrinsics"] = a.camera_extrinsics
        t[p + "hits"] = a.lidar_hits
    return {k: np.ascontiguousarray(v) for k, v in t.items()}


def _atomic_save(tensors: dict[str, np.ndarray], meta: dict[str, str], path: Path) -> None:
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def _shard_meta(path: Path) -> dict | None:
    """Metadata of a complete shard, or None if it is missing or unreadable."""
    if not path.exists():
        return None
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
        return json.loads(meta["stamp"])
    except Exception:  # a truncated or foreign file is simply regenerated
        return None


def _simulate(args: tuple[int, str]) -> Scene:
    seed, cfg_json = args
    return simulate_scene(seed, WorldConfig.from_dict(json.loads(cfg_json)))


def _shard_path(split_dir: Path, sh: int) -> Path:
    return split_dir / f"shard-{sh:05d}.safetensors"


def _check_world_json(out: Path, cfg: WorldConfig, seed: int) -> None:
    """Write ``world.json`` of a new dataset folder, or refuse a folder made with another config or seed."""
    world_json = out / "world.json"
    info = {"format": FORMAT_VERSION, "seed": seed, "config": cfg.to_dict(), "digest": cfg.digest()}
    if world_json.exists():
        old = json.loads(world_json.read_text())
        if old.get("digest") != cfg.digest() or old.get("seed") != seed:
            raise DatasetError(f"{world_json}: dataset was made with another world config or seed; use another folder")
    else:
        write_text(world_json, json.dumps(info, indent=2, sort_keys=True))


def _grown_size(index_path: Path, cfg: WorldConfig, seed: int, num_samples: int) -> int:
    """``num_samples``, or the size the split already has if larger (a split never shrinks)."""
    if index_path.exists():
        try:
            existing = json.loads(index_path.read_text())
        except json.JSONDecodeError:
            existing = {}
        if existing.get("digest") == cfg.digest() and existing.get("seed") == seed:
            num_samples = max(num_samples, int(existing.get("num_samples", 0)))
    return num_samples


def _counted(idx: Sequence[int], requested: int) -> int:
    """How many of the sample indices ``idx`` are among the first ``requested``."""
    return sum(1 for i in idx if i < requested)


def _shards_to_make(
    split_dir: Path,
    num_samples: int,
    shard_size: int,
    cfg: WorldConfig,
    seed: int,
    requested: int,
    progress: Callable[[int], None] | None,
) -> list[tuple[int, list[int]]]:
    """The (shard, sample indices) not complete on disk yet; ``progress`` is told of the complete ones."""
    n_shards = (num_samples + shard_size - 1) // shard_size
    todo: list[tuple[int, list[int]]] = []
    for sh in range(n_shards):
        idx = list(range(sh * shard_size, min(num_samples, (sh + 1) * shard_size)))
        meta = _shard_meta(_shard_path(split_dir, sh))
        if meta and meta.get("indices") == idx and meta.get("digest") == cfg.digest() and meta.get("seed") == seed:
            if progress:
                progress(_counted(idx, requested))
            continue
        todo.append((sh, idx))
    return todo


def _write_shard(
    split_dir: Path, sh: int, idx: list[int], scenes: list[Scene], cfg: WorldConfig, seed: int, split: str
) -> None:
    tensors: dict[str, np.ndarray] = {}
    for local, s in enumerate(scenes):
        tensors.update(_scene_tensors(local, s))
    meta = {
        "indices": idx,
        "digest": cfg.digest(),
        "seed": seed,
        "split": split,
        "samples": [
            {"scene_id": s.scene_id, "timestamp": s.timestamp, "agent_ids": [a.agent_id for a in s.agents]}
            for s in scenes
        ],
    }
    _atomic_save(tensors, {"stamp": json.dumps(meta)}, _shard_path(split_dir, sh))


def _simulate_shards(
    todo: list[tuple[int, list[int]]],
    split_dir: Path,
    split: str,
    cfg: WorldConfig,
    seed: int,
    workers: int,
    requested: int,
    progress: Callable[[int], None] | None,
) -> None:
    """Simulate and write the shards of ``todo``, in this process or in ``workers`` processes."""
    if workers <= 1:
        _make_shards(map, todo, split_dir, split, cfg, seed, requested, progress)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        _make_shards(pool.map, todo, split_dir, split, cfg, seed, requested, progress)


def _make_shards(
    mapper: Callable,
    todo: list[tuple[int, list[int]]],
    split_dir: Path,
    split: str,
    cfg: WorldConfig,
    seed: int,
    requested: int,
    progress: Callable[[int], None] | None,
) -> None:
    """Simulate each shard's scenes with ``mapper`` (``map`` or a pool's), then write the shard."""
    cfg_json = json.dumps(cfg.to_dict())
    for sh, idx in todo:
        scenes = []
        for i, s in zip(idx, mapper(_simulate, [(sample_seed(seed, split, i), cfg_json) for i in idx])):
            scenes.append(s)
            if progress:
                progress(_counted([i], requested))
        _write_shard(split_dir, sh, idx, scenes, cfg, seed, split)


def _write_index(split_dir: Path, split: str, num_samples: int, shard_size: int, cfg: WorldConfig, seed: int) -> None:
    shards = []
    for sh in range((num_samples + shard_size - 1) // shard_size):
        path = _shard_path(split_dir, sh)
        shards.append({"file": path.name, "count": len(_shard_meta(path)["indices"]), "sha256": sha256_file(path)})
    index = {
        "format": FORMAT_VERSION,
        "split": split,
        "num_samples": num_samples,
        "digest": cfg.digest(),
        "seed": seed,
        "shards": shards,
    }
    write_text(split_dir / "index.json", json.dumps(index, indent=2))


def generate_split(
    out_dir: str | Path,
    split: str,
    num_samples: int,
    cfg: WorldConfig,
    seed: int = 0,
    workers: int = 1,
    shard_size: int = SHARD_SIZE,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Make sure the split holds at least its first ``num_samples`` samples; returns the split folder.

    A split never shrinks: asking for fewer samples than it already has leaves
    it as it is (callers take the prefix they need), so concurrent jobs that
    want different sizes of the same split never rewrite each other's data.
    ``progress(n)`` is called with the number of requested samples finished.
    """
    if num_samples < 0:
        raise ValueError("num_samples must be >= 0")
    out = Path(out_dir)
    split_dir = out / split
    split_dir.mkdir(parents=True, exist_ok=True)
    _check_world_json(out, cfg, seed)
    requested = num_samples
    num_samples = _grown_size(split_dir / "index.json", cfg, seed, num_samples)
    todo = _shards_to_make(split_dir, num_samples, shard_size, cfg, seed, requested, progress)
    _simulate_shards(todo, split_dir, split, cfg, seed, workers, requested, progress)
    _write_index(split_dir, split, num_samples, shard_size, cfg, seed)
    return split_dir


# -- reading -----------------------------------------------------------------


class SceneShards(Sequence[Scene]):
    """Random access to the scenes of one generated split (numpy, no torch)."""

    def __init__(self, dataset: str | Path, split: str, verify: bool = False):
        self.dir = Path(dataset) / split
        index_path = self.dir / "index.json"
        if not index_path.exists():
            raise DatasetError(f"{index_path}: no such split; run `stamp world generate` first")
        try:
            self.index = json.loads(index_path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{index_path}: malformed index ({exc})") from None
        self._where: list[tuple[int, int]] = []
        for k, sh in enumerate(self.index["shards"]):
            path = self.dir / sh["file"]
            if not path.exists():
                raise DatasetError(f"{path}: shard listed in index.json is missing")
            if verify and sha256_file(path) != sh["sha256"]:
                raise DatasetError(f"{path}: sha256 does not match index.json (corrupted or edited)")
            self._where.extend((k, j) for j in range(sh["count"]))
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self._where)

    def _handle(self, k: int):
        if self._pid != os.getpid():  # re-open after fork (DataLoader workers)
            self._handles, self._pid = {}, os.getpid()
        if k not in self._handles:
            self._handles[k] = safe_open(str(self.dir / self.index["shards"][k]["file"]), framework="numpy")
        return self._handles[k]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        k, j = self._where[i]
        f = self._handle(k)
        meta = json.loads(f.metadata()["stamp"])["samples"][j]
        g = lambda name: f.get_tensor(f"{j}.{name}")  # noqa: E731
        agents = [
            AgentFrame(
                agent_id=agent_id,
                lidar_pose=g(f"{a}.pose"),
                lidar=g(f"{a}.lidar"),
                camera_images=g(f"{a}.images"),
                camera_intrinsics=g(f"{a}.intrinsics"),
                camera_extrinsics=g(f"{a}.extrinsics"),
                lidar_hits=g(f"{a}.hits"),
            )
            for a, agent_id in enumerate(meta["agent_ids"])
        ]
        return Scene(
            meta["scene_id"],
            meta["timestamp"],
            RoadMap(g("roads"), g("lanes"), g("buildings")),
            g("vehicles"),
            g("vehicle_ids"),
            agents,
        )

    def __iter__(self) -> Iterator[Scene]:
        for i in range(len(self)):
            yield self[i]


# -- the embedded world's scenes ----------------------------------------------


def _held(data: Path, split: str) -> int:
    """How many scenes ``split`` of the dataset in ``data`` holds (0 when it does not exist yet)."""
    try:
        return len(SceneShards(data, split))
    except DatasetError:
        return 0


def first_scenes(
    split: str,
    n: int | None = None,
    root: str | Path | None = None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    workers: int = 2,
    generate: bool = True,
) -> Sequence[Scene]:
    """The first ``n`` scenes of ``split`` of the embedded world (the default :class:`WorldConfig`,
    dataset ``seed``, under ``root`` or :func:`default_root`), as a list.

    Scenes the split does not hold yet are generated first (:func:`generate_split`
    with ``workers`` processes; ``progress(k)`` is told of each ``k`` requested
    samples finished); the ones it holds are read, not generated again, and a
    split that holds enough is only read (nothing is written). With
    ``generate=False`` nothing is written and a split too short to read raises
    :class:`DatasetError` (a reader waiting for another process to generate).
    With ``n`` None: every scene the split holds, read lazily (a
    :class:`SceneShards`); a split that does not exist yet is generated at its
    standard size (:data:`SPLIT_SIZES`) first.
    """
    data = default_dataset(root, seed)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if n is None:
        if _held(data, split) == 0 and generate:
            generate_split(
                data, split, SPLIT_SIZES[split], WorldConfig(), seed=seed, workers=workers, progress=progress
            )
        return SceneShards(data, split)
    if n < 0:
        raise ValueError(f"the first {n} scenes of {split!r}: n must be >= 0")
    if generate and _held(data, split) < n:
        generate_split(data, split, n, WorldConfig(), seed=seed, workers=workers, progress=progress)
    elif generate and progress is not None:
        progress(n)  # all of them were there already
    scenes = SceneShards(data, split)
    if len(scenes) < n:
        raise DatasetError(f"{scenes.dir}: holds {len(scenes)} scenes, {n} asked for")
    return scenes[:n]
