"""Generated datasets of the simulated world as safetensors shards (numpy only;
the torch Dataset and collate live in :mod:`stamp_deploy.world.loader`).

Layout of a dataset folder (one per world configuration)::

    ROOT/<config digest>/world.json             the WorldConfig and seed
    ROOT/<config digest>/<split>/index.json     sample count, shard list with sha256
    ROOT/<config digest>/<split>/shard-00000.safetensors
    ROOT/<config digest>/sequences/<split>/index.json, shard-00000.safetensors, ...   10 Hz sequences

Every sample's seed is derived from (dataset seed, split, index), so splits are
disjoint and any sample can be regenerated alone, whatever the worker count.
Shards are written atomically and a rerun skips shards that are complete, so
an interrupted ``stamp world generate`` (or ``stamp world sequences``) resumes where it stopped.

A snapshot shard holds, for its i-th sample, ``i.vehicles``, ``i.vehicle_ids``,
``i.roads``, ``i.lanes``, ``i.buildings`` and per CAV k ``i.k.pose``, ``i.k.lidar``,
``i.k.images``, ``i.k.intrinsics``, ``i.k.extrinsics``, ``i.k.hits``; its ``stamp``
metadata (JSON) holds ``indices``, ``digest``, ``seed``, ``split`` and per sample
``scene_id``, ``timestamp``, ``agent_ids``.

A sequence shard (:class:`~stamp_deploy.world.sequence.SceneSequence`) holds
``i.start``, ``i.velocity``, ``i.vehicle_ids``, the map tensors, and per capture
n of CAV k ``i.n.k.pose`` ... ``i.n.k.hits`` (the six capture tensors above). Its
metadata adds ``sequence_format``, ``period_s`` and ``frames`` (also in its
split's index.json; a shard whose values differ is made again) and per sample
``scene_id``, ``agents`` (indices into the vehicles), ``agent_ids`` and
``phases`` (seconds).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from ..atomic import atomic_path, sha256_file, write_text
from .sample import AgentFrame, RoadMap, Scene
from .sequence import PERIOD_S, SEQUENCE_FRAMES, SceneSequence, simulate_sequence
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
    "SEQUENCE_SPLIT_SIZES",
    "generate_sequences",
    "SequenceShards",
    "first_sequences",
]

SPLITS = {"train": 0, "val": 1, "test": 2}
SPLIT_SIZES = {"train": 800, "val": 100, "test": 200}  # each split's standard size (`stamp world generate`'s defaults)
SHARD_SIZE = 50
FORMAT_VERSION = 1
SEQUENCE_SPLIT_SIZES = {"train": 100, "val": 20, "test": 40}  # each sequence split's standard size
SEQUENCE_SHARD_SIZE = 10  # a sequence holds SEQUENCE_FRAMES captures per CAV: about 7 scenes' worth
SEQUENCE_FORMAT_VERSION = 1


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


def _frame_tensors(p: str, a: AgentFrame) -> dict[str, np.ndarray]:
    """One capture's tensors under the key prefix ``p``."""
    return {
        p + "pose": a.lidar_pose,
        p + "lidar": a.lidar,
        p + "images": a.camera_images,
        p + "intrinsics": a.camera_intrinsics,
        p + "extrinsics": a.camera_extrinsics,
        p + "hits": a.lidar_hits,
    }


def _read_frame(g: Callable[[str], np.ndarray], p: str, agent_id: int) -> AgentFrame:
    """The capture stored under the key prefix ``p`` (``g`` reads one of the sample's tensors)."""
    return AgentFrame(
        agent_id=agent_id,
        lidar_pose=g(p + "pose"),
        lidar=g(p + "lidar"),
        camera_images=g(p + "images"),
        camera_intrinsics=g(p + "intrinsics"),
        camera_extrinsics=g(p + "extrinsics"),
        lidar_hits=g(p + "hits"),
    )


def _map_tensors(i: int, m: RoadMap) -> dict[str, np.ndarray]:
    return {f"{i}.roads": m.roads, f"{i}.lanes": m.lanes, f"{i}.buildings": m.buildings}


def _scene_tensors(i: int, s: Scene) -> dict[str, np.ndarray]:
    t = {f"{i}.vehicles": s.vehicles, f"{i}.vehicle_ids": s.vehicle_ids, **_map_tensors(i, s.road_map)}
    for k, a in enumerate(s.agents):
        t.update(_frame_tensors(f"{i}.{k}.", a))
    return {k: np.ascontiguousarray(v) for k, v in t.items()}


def _describe_scene(s: Scene) -> dict:
    return {"scene_id": s.scene_id, "timestamp": s.timestamp, "agent_ids": [a.agent_id for a in s.agents]}


def _sequence_tensors(i: int, s: SceneSequence) -> dict[str, np.ndarray]:
    t = {
        f"{i}.start": s.start,
        f"{i}.velocity": s.velocity,
        f"{i}.vehicle_ids": s.vehicle_ids,
        **_map_tensors(i, s.road_map),
    }
    for n, row in enumerate(s.frames):
        for k, a in enumerate(row):
            t.update(_frame_tensors(f"{i}.{n}.{k}.", a))
    return {k: np.ascontiguousarray(v) for k, v in t.items()}


def _describe_sequence(s: SceneSequence) -> dict:
    return {
        "scene_id": s.scene_id,
        "agents": s.agents,
        "agent_ids": [int(s.vehicle_ids[a]) for a in s.agents],
        "phases": [float(p) for p in s.phases],
    }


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


def _simulate_sequence(args: tuple[int, str], frames: int) -> SceneSequence:
    seed, cfg_json = args
    return simulate_sequence(seed, WorldConfig.from_dict(json.loads(cfg_json)), frames=frames)


@dataclass(frozen=True)
class _Kind:
    """One kind of sample the shard machinery stores: snapshot scenes or sequences."""

    simulate: Callable[[tuple[int, str]], Any]  # (sample seed, config json) -> sample; picklable for worker pools
    tensors: Callable[[int, Any], dict[str, np.ndarray]]  # (index in shard, sample) -> its tensors
    describe: Callable[[Any], dict]  # the sample's entry in the shard's metadata
    stamp: dict  # recorded in every shard and index of this kind; a shard that differs is made again
    folder: str  # the split folders' parent inside a dataset folder ("" for the dataset folder itself)


_SCENES = _Kind(_simulate, _scene_tensors, _describe_scene, {}, "")


def _sequence_kind(frames: int) -> _Kind:
    stamp = {"sequence_format": SEQUENCE_FORMAT_VERSION, "period_s": PERIOD_S, "frames": int(frames)}
    return _Kind(
        partial(_simulate_sequence, frames=int(frames)), _sequence_tensors, _describe_sequence, stamp, "sequences"
    )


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


def _same_kind(meta: dict, cfg: WorldConfig, seed: int, kind: _Kind) -> bool:
    """Whether a shard's or index's metadata was made with this config, seed and kind."""
    if meta.get("digest") != cfg.digest() or meta.get("seed") != seed:
        return False
    return all(meta.get(k) == v for k, v in kind.stamp.items())


def _grown_size(index_path: Path, cfg: WorldConfig, seed: int, num_samples: int, kind: _Kind) -> int:
    """``num_samples``, or the size the split already has if larger (a split never shrinks)."""
    if index_path.exists():
        try:
            existing = json.loads(index_path.read_text())
        except json.JSONDecodeError:
            existing = {}
        if _same_kind(existing, cfg, seed, kind):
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
    kind: _Kind,
) -> list[tuple[int, list[int]]]:
    """The (shard, sample indices) not complete on disk yet; ``progress`` is told of the complete ones."""
    n_shards = (num_samples + shard_size - 1) // shard_size
    todo: list[tuple[int, list[int]]] = []
    for sh in range(n_shards):
        idx = list(range(sh * shard_size, min(num_samples, (sh + 1) * shard_size)))
        meta = _shard_meta(_shard_path(split_dir, sh))
        if meta and meta.get("indices") == idx and _same_kind(meta, cfg, seed, kind):
            if progress:
                progress(_counted(idx, requested))
            continue
        todo.append((sh, idx))
    return todo


def _write_shard(
    split_dir: Path, sh: int, idx: list[int], samples: list, cfg: WorldConfig, seed: int, split: str, kind: _Kind
) -> None:
    tensors: dict[str, np.ndarray] = {}
    for local, s in enumerate(samples):
        tensors.update(kind.tensors(local, s))
    meta = {
        "indices": idx,
        "digest": cfg.digest(),
        "seed": seed,
        "split": split,
        "samples": [kind.describe(s) for s in samples],
        **kind.stamp,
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
    kind: _Kind,
) -> None:
    """Simulate and write the shards of ``todo``, in this process or in ``workers`` processes."""
    if workers <= 1:
        _make_shards(map, todo, split_dir, split, cfg, seed, requested, progress, kind)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        _make_shards(pool.map, todo, split_dir, split, cfg, seed, requested, progress, kind)


def _make_shards(
    mapper: Callable,
    todo: list[tuple[int, list[int]]],
    split_dir: Path,
    split: str,
    cfg: WorldConfig,
    seed: int,
    requested: int,
    progress: Callable[[int], None] | None,
    kind: _Kind,
) -> None:
    """Simulate each shard's samples with ``mapper`` (``map`` or a pool's), then write the shard."""
    cfg_json = json.dumps(cfg.to_dict())
    for sh, idx in todo:
        samples = []
        for i, s in zip(idx, mapper(kind.simulate, [(sample_seed(seed, split, i), cfg_json) for i in idx])):
            samples.append(s)
            if progress:
                progress(_counted([i], requested))
        _write_shard(split_dir, sh, idx, samples, cfg, seed, split, kind)


def _write_index(
    split_dir: Path, split: str, num_samples: int, shard_size: int, cfg: WorldConfig, seed: int, kind: _Kind
) -> None:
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
        **kind.stamp,
        "shards": shards,
    }
    write_text(split_dir / "index.json", json.dumps(index, indent=2))


def _generate(
    kind: _Kind,
    out_dir: str | Path,
    split: str,
    num_samples: int,
    cfg: WorldConfig,
    seed: int,
    workers: int,
    shard_size: int,
    progress: Callable[[int], None] | None,
) -> Path:
    """Make sure the split of ``kind`` holds at least its first ``num_samples`` samples; returns its folder."""
    if num_samples < 0:
        raise ValueError("num_samples must be >= 0")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    out = Path(out_dir)
    split_dir = out / kind.folder / split
    split_dir.mkdir(parents=True, exist_ok=True)
    _check_world_json(out, cfg, seed)
    requested = num_samples
    num_samples = _grown_size(split_dir / "index.json", cfg, seed, num_samples, kind)
    todo = _shards_to_make(split_dir, num_samples, shard_size, cfg, seed, requested, progress, kind)
    _simulate_shards(todo, split_dir, split, cfg, seed, workers, requested, progress, kind)
    _write_index(split_dir, split, num_samples, shard_size, cfg, seed, kind)
    return split_dir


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
    return _generate(_SCENES, out_dir, split, num_samples, cfg, seed, workers, shard_size, progress)


def generate_sequences(
    out_dir: str | Path,
    split: str,
    num_samples: int,
    cfg: WorldConfig,
    seed: int = 0,
    workers: int = 1,
    shard_size: int = SEQUENCE_SHARD_SIZE,
    progress: Callable[[int], None] | None = None,
    frames: int = SEQUENCE_FRAMES,
) -> Path:
    """Make sure ``out_dir/sequences/split`` holds at least its first ``num_samples`` sequences of ``frames``
    frames; returns that folder.

    Sequence i is :func:`~stamp_deploy.world.sequence.simulate_sequence` of
    ``sample_seed(seed, split, i)``, so it starts from scene i of the snapshot
    split. Resumable and never shrinking, as :func:`generate_split`; shards
    made with another ``frames`` are made again.
    """
    return _generate(_sequence_kind(frames), out_dir, split, num_samples, cfg, seed, workers, shard_size, progress)


# -- reading -----------------------------------------------------------------


class _Shards(Sequence):
    """Random access to the samples of one generated split folder (numpy, no torch)."""

    def __init__(self, split_dir: Path, verify: bool, command: str):
        self.dir = split_dir
        index_path = self.dir / "index.json"
        if not index_path.exists():
            raise DatasetError(f"{index_path}: no such split; run `{command}` first")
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

    def _read(self, meta: dict, g: Callable[[str], np.ndarray]):
        raise NotImplementedError

    def meta(self, i: int) -> dict:
        """Sample ``i``'s entry in its shard's metadata (ids, agent ids, ...), without reading its tensors."""
        k, j = self._where[i]
        return json.loads(self._handle(k).metadata()["stamp"])["samples"][j]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        k, j = self._where[i]
        f = self._handle(k)
        meta = json.loads(f.metadata()["stamp"])["samples"][j]
        return self._read(meta, lambda name: f.get_tensor(f"{j}.{name}"))

    def __iter__(self) -> Iterator:
        for i in range(len(self)):
            yield self[i]


class SceneShards(_Shards, Sequence[Scene]):
    """Random access to the scenes of one generated split (numpy, no torch)."""

    def __init__(self, dataset: str | Path, split: str, verify: bool = False):
        super().__init__(Path(dataset) / split, verify, "stamp world generate")

    def _read(self, meta: dict, g: Callable[[str], np.ndarray]) -> Scene:
        agents = [_read_frame(g, f"{a}.", agent_id) for a, agent_id in enumerate(meta["agent_ids"])]
        return Scene(
            meta["scene_id"],
            meta["timestamp"],
            RoadMap(g("roads"), g("lanes"), g("buildings")),
            g("vehicles"),
            g("vehicle_ids"),
            agents,
        )


class SequenceShards(_Shards, Sequence[SceneSequence]):
    """Random access to the sequences of one generated split (``dataset/sequences/split``; numpy, no torch)."""

    def __init__(self, dataset: str | Path, split: str, verify: bool = False):
        super().__init__(Path(dataset) / "sequences" / split, verify, "stamp world sequences")
        self.frames = int(self.index.get("frames", 0))

    def _read(self, meta: dict, g: Callable[[str], np.ndarray]) -> SceneSequence:
        frames = [
            [_read_frame(g, f"{n}.{k}.", agent_id) for k, agent_id in enumerate(meta["agent_ids"])]
            for n in range(self.frames)
        ]
        return SceneSequence(
            meta["scene_id"],
            RoadMap(g("roads"), g("lanes"), g("buildings")),
            g("vehicle_ids"),
            g("start"),
            g("velocity"),
            meta["agents"],
            np.asarray(meta["phases"], dtype=np.float64),
            frames,
        )


# -- the embedded world's scenes ----------------------------------------------


def _held(reader: Callable[[], Sequence]) -> int:
    """How many samples ``reader()`` finds (0 when the split does not exist yet)."""
    try:
        return len(reader())
    except DatasetError:
        return 0


def _first(
    what: str,
    make: Callable[[int], Path],
    read: Callable[[], Sequence],
    standard: int,
    split: str,
    n: int | None,
    progress: Callable[[int], None] | None,
    generate: bool,
) -> Sequence:
    """The first ``n`` samples of a split (see :func:`first_scenes`): ``make(k)`` generates its first ``k``,
    ``read()`` opens it, ``standard`` is its size when ``n`` is None."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if n is None:
        if _held(read) == 0 and generate:
            make(standard)
        return read()
    if n < 0:
        raise ValueError(f"the first {n} {what} of {split!r}: n must be >= 0")
    if generate and _held(read) < n:
        make(n)
    elif generate and progress is not None:
        progress(n)  # all of them were there already
    samples = read()
    if len(samples) < n:
        raise DatasetError(f"{samples.dir}: holds {len(samples)} {what}, {n} asked for")
    return samples[:n]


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

    def make(k: int) -> Path:
        return generate_split(data, split, k, WorldConfig(), seed=seed, workers=workers, progress=progress)

    standard = SPLIT_SIZES.get(split, 0)  # an unknown split is refused by _first
    return _first("scenes", make, lambda: SceneShards(data, split), standard, split, n, progress, generate)


def first_sequences(
    split: str,
    n: int | None = None,
    root: str | Path | None = None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    workers: int = 2,
    generate: bool = True,
) -> Sequence[SceneSequence]:
    """The first ``n`` sequences of ``split`` of the embedded world, as :func:`first_scenes` gives its scenes:
    generated first where the split holds fewer (:func:`generate_sequences`, default frames), read where it
    holds them; ``n`` None: every sequence it holds (a :class:`SequenceShards`), a split that does not exist
    yet generated at its standard size (:data:`SEQUENCE_SPLIT_SIZES`) first."""
    data = default_dataset(root, seed)

    def make(k: int) -> Path:
        return generate_sequences(data, split, k, WorldConfig(), seed=seed, workers=workers, progress=progress)

    standard = SEQUENCE_SPLIT_SIZES.get(split, 0)  # an unknown split is refused by _first
    return _first("sequences", make, lambda: SequenceShards(data, split), standard, split, n, progress, generate)
