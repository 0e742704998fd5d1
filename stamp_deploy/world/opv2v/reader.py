"""Reading OPV2V folders into :class:`~stamp_deploy.world.sample.Scene` objects (numpy only).

How the frame of every agent becomes one scene (vehicle union, order, LiDAR
hits, scene id, road map) is described in ``docs/formats/opv2v.md``.
"""

from __future__ import annotations

import logging
import operator
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...geometry.pose import transform_boxes, x_to_world
from ..sample import AgentFrame, RoadMap, Scene
from .conventions import CenterConvention, _check_center_convention, _count_points_in_boxes, _default_ego_box
from .frame import _ABSENT, _AgentRecord, _floats, _load_yaml, _parse_id, _read_agent
from .layout import (
    _FRAME_SUFFIXES,
    _ID_RE,
    _TIMESTAMP_RE,
    MAP_FILE,
    OPV2VFormatError,
    _timestamp_str,
    scenario_scene_id,
)

__all__ = ["OPV2VDataset", "read_scene", "read_sequence", "list_frames"]

log = logging.getLogger(__package__)  # "stamp_deploy.world.opv2v", as before the module became a package


# --------------------------------------------------------------------------- folders and maps


def _agent_dirs(scenario_dir: Path) -> list[tuple[int, Path]]:
    try:
        entries = list(scenario_dir.iterdir())
    except FileNotFoundError:
        raise OPV2VFormatError(f"{scenario_dir}: no such scenario folder") from None
    except OSError as exc:
        raise OPV2VFormatError(f"{scenario_dir}: cannot list scenario folder: {exc}") from None
    agents = [(int(p.name), p) for p in entries if _ID_RE.fullmatch(p.name) and p.is_dir()]
    return sorted(agents)


def _read_map(scenario_dir: Path) -> RoadMap:
    path = scenario_dir / MAP_FILE
    if not path.exists():
        return RoadMap(np.zeros((0, 5)), np.zeros((0, 4)), np.zeros((0, 7)))
    doc = _load_yaml(path, "road map file")
    arrays = []
    for key, width in (("roads", 5), ("lanes", 4), ("buildings", 7)):
        value = doc.get(key) or []
        if not isinstance(value, list):
            raise OPV2VFormatError(f"{path}: '{key}' must be a list, got {type(value).__name__}")
        arrays.append(_floats(path, value, (len(value), width), key) if value else np.zeros((0, width)))
    return RoadMap(*arrays)


def _copy_map(road_map: RoadMap) -> RoadMap:
    return RoadMap(road_map.roads.copy(), road_map.lanes.copy(), road_map.buildings.copy())


def _road_map(scenario_dir: Path, map_cache: dict[Path, RoadMap] | None) -> RoadMap:
    if map_cache is None:
        return _read_map(scenario_dir)
    if scenario_dir not in map_cache:
        map_cache[scenario_dir] = _read_map(scenario_dir)
    return _copy_map(map_cache[scenario_dir])


# --------------------------------------------------------------------------- one scene


def _present_agents(scenario_dir: Path, ts: str) -> list[tuple[int, Path]]:
    """The agent folders that have any file of frame ``ts`` (the others are logged and skipped)."""
    agents = _agent_dirs(scenario_dir)
    if not agents:
        raise OPV2VFormatError(f"{scenario_dir}: no agent folders (integer-named) in scenario")
    present = []
    for aid, agent_dir in agents:
        if (agent_dir / f"{ts}.yaml").exists() or any((agent_dir / f"{ts}{s}").exists() for s in _FRAME_SUFFIXES):
            present.append((aid, agent_dir))
        else:
            log.warning("%s: agent %d has no frame %s; skipped", scenario_dir, aid, ts)
    if not present:
        raise OPV2VFormatError(f"{agents[0][1] / (ts + '.yaml')}: missing yaml file (no agent has frame {ts})")
    return present


def _vehicle_boxes(records: list[_AgentRecord]) -> dict[int, np.ndarray]:
    """Vehicle union: own boxes first (authoritative), then the yaml lists in agent order,
    then a default box for a CAV recorded nowhere (real OPV2V data only)."""
    boxes: dict[int, np.ndarray] = {}
    for rec in records:
        if isinstance(rec.ego_box, np.ndarray):
            boxes[rec.agent_id] = rec.ego_box
    for rec in records:
        for vid, box in rec.vehicles.items():
            boxes.setdefault(vid, box)
    for rec in records:
        if rec.ego_box is _ABSENT and rec.agent_id not in boxes:
            boxes[rec.agent_id] = _default_ego_box(rec.pose)
    return boxes


def _vehicle_order(ego: _AgentRecord, boxes: dict[int, np.ndarray]) -> list[int]:
    """The ego's ``stamp_vehicle_ids`` (ids it names that have a box), then the other ids sorted."""
    raw_order = ego.doc.get("stamp_vehicle_ids")
    if not isinstance(raw_order, list):
        return sorted(boxes)
    order: list[int] = []
    for k in raw_order:
        vid = _parse_id(ego.yaml_path, k, "stamp_vehicle_ids entry")
        if vid in boxes and vid not in order:
            order.append(vid)
    return order + sorted(set(boxes) - set(order))


def _agent_frame(rec: _AgentRecord, order: list[int], vehicles: np.ndarray) -> AgentFrame:
    """The record as an AgentFrame; LiDAR hits not recorded are counted in the vehicle boxes."""
    counts = np.array([rec.hits.get(vid, 0) for vid in order], dtype=np.int32)
    missing = [k for k, vid in enumerate(order) if vid not in rec.hits]
    if missing:
        local = transform_boxes(vehicles[missing], np.linalg.inv(x_to_world(rec.pose)))
        counts[missing] = _count_points_in_boxes(rec.points, local)
    return AgentFrame(
        agent_id=rec.agent_id,
        lidar_pose=rec.pose,
        lidar=rec.points,
        camera_images=rec.images,
        camera_intrinsics=rec.intrinsics,
        camera_extrinsics=rec.extrinsics,
        lidar_hits=counts,
    )


def _scene_id(ego: _AgentRecord, scenario_dir: Path) -> int:
    raw_id = ego.doc.get("stamp_scene_id")
    if raw_id is None:
        return scenario_scene_id(scenario_dir.name)
    if isinstance(raw_id, bool) or not isinstance(raw_id, int):
        raise OPV2VFormatError(f"{ego.yaml_path}: stamp_scene_id must be an integer, got {raw_id!r}")
    return raw_id


def _read_scene(
    scenario_dir: Path, ts: str, load_images: bool, map_cache: dict[Path, RoadMap] | None, convention: str
) -> Scene:
    present = _present_agents(scenario_dir, ts)
    records = [_read_agent(aid, agent_dir, ts, load_images, convention) for aid, agent_dir in present]
    boxes = _vehicle_boxes(records)
    ego = records[0]
    order = _vehicle_order(ego, boxes)
    vehicles = np.array([boxes[v] for v in order], dtype=np.float64).reshape(-1, 7)
    agent_frames = [_agent_frame(rec, order, vehicles) for rec in records]
    scene_id = _scene_id(ego, scenario_dir)
    return Scene(
        scene_id=scene_id,
        timestamp=int(ts),
        road_map=_road_map(scenario_dir, map_cache),
        vehicles=vehicles,
        vehicle_ids=np.array(order, dtype=np.int64),
        agents=agent_frames,
    )


def read_scene(
    root,
    split: str,
    scenario: str,
    timestamp,
    *,
    load_images: bool = True,
    center_convention: CenterConvention = "opencood",
) -> Scene:
    """Read one frame ``root/split/scenario/*/timestamp.*`` as a :class:`Scene`.

    ``timestamp`` is the file stem (``"000068"``) or an int (zero-padded to 6
    digits). With ``load_images=False`` the PNGs are not opened and each agent's
    ``camera_images`` is an empty ``(C, 0, 0, 3)`` array. A vehicle's box
    centre is ``location + center`` (``center_convention="opencood"``, the
    field's reference loaders) or ``location + R(angle) @ center``
    (``"rotated"``), see ``docs/formats/opv2v.md``. Raises
    :class:`OPV2VFormatError` naming the offending file.
    """
    convention = _check_center_convention(center_convention)
    return _read_scene(Path(root) / split / scenario, _timestamp_str(timestamp), load_images, None, convention)


# --------------------------------------------------------------------------- splits


def _scenario_sort_key(name: str) -> tuple:
    return (0, int(name), name) if _TIMESTAMP_RE.fullmatch(name) else (1, 0, name)


def list_frames(root, split: str) -> list[tuple[str, str]]:
    """All ``(scenario, timestamp)`` frames of a split, sorted.

    A scenario's timestamps are those with a yaml file for its first agent
    (the ego) in numeric order; scenario folders without agent folders are
    skipped (logged).
    """
    split_dir = Path(root) / split
    if not split_dir.is_dir():
        raise OPV2VFormatError(f"{split_dir}: no such split folder")
    frames: list[tuple[str, str]] = []
    scenarios = sorted(
        (p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith(".")),
        key=lambda p: _scenario_sort_key(p.name),
    )
    for scenario_dir in scenarios:
        agents = _agent_dirs(scenario_dir)
        if not agents:
            log.warning("%s: no agent folders; scenario skipped", scenario_dir)
            continue
        frames.extend((scenario_dir.name, s) for s in _timestamps(agents[0][1]))
    return frames


def _timestamps(ego_dir: Path) -> list[str]:
    """The timestamps with a yaml file in an agent folder, in numeric order."""
    stamps = [p.name[: -len(".yaml")] for p in ego_dir.iterdir() if p.name.endswith(".yaml")]
    return sorted((s for s in stamps if _TIMESTAMP_RE.fullmatch(s)), key=lambda s: (int(s), s))


def read_sequence(
    scenario_dir, *, load_images: bool = True, center_convention: CenterConvention = "opencood"
) -> list[Scene]:
    """Every frame of one scenario folder, in timestamp order, as Scenes (``Scene.timestamp`` the file
    stem as an int): consecutive frames of an OPV2V scenario are 10 Hz apart. The timestamps are those
    of the first agent (the ego), as :func:`list_frames`; ``load_images`` and ``center_convention``
    are :func:`read_scene`'s."""
    convention = _check_center_convention(center_convention)
    scenario_dir = Path(scenario_dir)
    agents = _agent_dirs(scenario_dir)
    if not agents:
        raise OPV2VFormatError(f"{scenario_dir}: no agent folders (integer-named) in scenario")
    maps: dict[Path, RoadMap] = {}
    return [_read_scene(scenario_dir, ts, load_images, maps, convention) for ts in _timestamps(agents[0][1])]


class OPV2VDataset(Sequence):
    """The frames of one split as a plain sequence of :class:`Scene` (no torch).

    ``dataset[i]`` reads frame ``dataset.frames[i]`` from disk on every access;
    the scenario road maps are read once and cached. ``load_images`` and
    ``center_convention`` are those of :func:`read_scene`.
    """

    def __init__(self, root, split: str, *, load_images: bool = True, center_convention: CenterConvention = "opencood"):
        self.root = Path(root)
        self.split = split
        self.load_images = bool(load_images)
        self.center_convention = _check_center_convention(center_convention)
        self.frames: list[tuple[str, str]] = list_frames(self.root, split)
        self._maps: dict[Path, RoadMap] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(len(self))[index]]
        i = operator.index(index)
        n = len(self.frames)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        scenario, ts = self.frames[i]
        return _read_scene(self.root / self.split / scenario, ts, self.load_images, self._maps, self.center_convention)

    def __repr__(self) -> str:
        return f"OPV2VDataset(root={str(self.root)!r}, split={self.split!r}, frames={len(self.frames)})"
