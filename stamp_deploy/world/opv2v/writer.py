"""Writing :class:`~stamp_deploy.world.sample.Scene` objects as OPV2V folders, every file atomically.

The files and yaml keys written are described in ``docs/formats/opv2v.md``.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from ...atomic import write_bytes
from ..sample import AgentFrame, RoadMap, Scene
from ..sequence import SceneSequence
from .conventions import _OPENCV_TO_UE4, CenterConvention, _box_to_opv2v, _camera_cords, _check_center_convention
from .layout import MAP_FILE, _timestamp_str, default_scenario_name
from .pcd import _pcd_bytes

__all__ = ["write_scene", "write_split", "write_sequence"]

_BaseDumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def _dump_yaml(data: Mapping) -> bytes:
    return yaml.dump(data, Dumper=_BaseDumper, sort_keys=False, default_flow_style=None, width=1 << 16).encode()


def _png_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), mode="RGB").save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


def _map_dict(road_map: RoadMap) -> dict:
    return {
        "roads": road_map.roads.tolist(),
        "lanes": road_map.lanes.tolist(),
        "buildings": road_map.buildings.tolist(),
    }


def _check_folder_name(kind: str, name: str) -> str:
    name = str(name)
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"{kind} must be a plain folder name, got {name!r}")
    return name


# --------------------------------------------------------------------------- checks


def _check_agent(scene: Scene, agent: AgentFrame) -> None:
    where = f"scene {scene.scene_id}, agent {agent.agent_id}"
    n = len(agent.camera_intrinsics)
    imgs = agent.camera_images
    if imgs.ndim != 4 or imgs.shape[-1] != 3 or len(imgs) != n or len(agent.camera_extrinsics) != n:
        raise ValueError(
            f"{where}: camera_images {imgs.shape}, intrinsics {agent.camera_intrinsics.shape} and extrinsics "
            f"{agent.camera_extrinsics.shape} must describe the same cameras, images (C, H, W, 3)"
        )
    if n == 0 or imgs.shape[1] == 0 or imgs.shape[2] == 0:
        raise ValueError(f"{where}: needs at least one non-empty camera image, got {imgs.shape}")
    for name, arr in (
        ("lidar_pose", agent.lidar_pose),
        ("intrinsics", agent.camera_intrinsics),
        ("extrinsics", agent.camera_extrinsics),
    ):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: {name} has non-finite values")


def _check_scene(scene: Scene) -> list[int]:
    """Refuse a scene that cannot be written; returns its vehicle ids as ints."""
    agent_ids = [a.agent_id for a in scene.agents]
    if len(set(agent_ids)) != len(agent_ids):
        raise ValueError(f"scene {scene.scene_id}: duplicate agent ids {agent_ids}")
    vehicle_ids = [int(v) for v in scene.vehicle_ids]
    if len(set(vehicle_ids)) != len(vehicle_ids):
        raise ValueError(f"scene {scene.scene_id}: duplicate vehicle ids")
    if not np.all(np.isfinite(scene.vehicles)):
        raise ValueError(f"scene {scene.scene_id}: vehicle boxes have non-finite values")
    for agent in scene.agents:
        _check_agent(scene, agent)
    return vehicle_ids


# --------------------------------------------------------------------------- one agent


def _pose_keys(agent: AgentFrame, ego_speeds: Mapping[int, float] | None) -> dict[str, Any]:
    pose = [float(v) for v in agent.lidar_pose]
    return {
        "lidar_pose": pose,
        "true_ego_pos": list(pose),
        "predicted_ego_pos": list(pose),
        "ego_speed": float((ego_speeds or {}).get(agent.agent_id, 0.0)),
    }


def _camera_key(agent: AgentFrame, c: int) -> dict[str, Any]:
    extrinsic_ue = agent.camera_extrinsics[c].astype(np.float64) @ _OPENCV_TO_UE4.T
    return {
        "cords": _camera_cords(agent.lidar_pose, extrinsic_ue),
        "extrinsic": extrinsic_ue.tolist(),
        "intrinsic": agent.camera_intrinsics[c].astype(np.float64).tolist(),
    }


def _scene_keys(scene: Scene, agent: AgentFrame, vehicle_ids: list[int], boxes: dict, opv2v_boxes: dict) -> dict:
    """``vehicles`` (every scene vehicle but the agent itself) and our ``stamp_*`` keys."""
    own = boxes.get(agent.agent_id)
    return {
        "vehicles": {vid: opv2v_boxes[vid] for vid in vehicle_ids if vid != agent.agent_id},
        "stamp_scene_id": int(scene.scene_id),
        "stamp_vehicle_ids": vehicle_ids,
        "stamp_ego_box": None if own is None else [float(v) for v in own],
        "stamp_lidar_hits": {vid: int(h) for vid, h in zip(vehicle_ids, agent.lidar_hits.tolist())},
    }


def _write_cameras(agent_dir: Path, ts: str, agent: AgentFrame, doc: dict[str, Any]) -> None:
    """Each camera's PNG, and its ``cameraN`` key into ``doc``."""
    for c in range(len(agent.camera_intrinsics)):
        write_bytes(agent_dir / f"{ts}_camera{c}.png", _png_bytes(agent.camera_images[c]))
        doc[f"camera{c}"] = _camera_key(agent, c)


# --------------------------------------------------------------------------- scenes


def write_scene(
    scene: Scene,
    root,
    split: str,
    scenario: str | None = None,
    *,
    ego_speeds: Mapping[int, float] | None = None,
    center_convention: CenterConvention = "opencood",
) -> Path:
    """Write ``scene`` as one OPV2V frame under ``root/split/scenario``; returns the scenario folder.

    ``scenario`` defaults to :func:`default_scenario_name` (``f"{scene_id:06d}"``);
    the timestamp is ``f"{scene.timestamp:06d}"``. One folder per agent, named
    by ``agent_id``. ``ego_speeds`` (agent id -> km/h) fills OPV2V's
    ``ego_speed`` key, 0.0 when not given. The scenario's road map goes to
    ``scenario_map.yaml`` (rewritten by every frame of the scenario).
    Existing files of the same frame are replaced. Each vehicle entry is
    written so that ``center_convention`` (that of :func:`.reader.read_scene`)
    reads its box back; the boxes written here have no roll or pitch and their
    ``center`` offset points straight up, so both conventions write the same
    files (``docs/formats/opv2v.md``).
    """
    convention = _check_center_convention(center_convention)
    split = _check_folder_name("split", split)
    scenario = _check_folder_name("scenario", default_scenario_name(scene) if scenario is None else scenario)
    ts = _timestamp_str(int(scene.timestamp))
    vehicle_ids = _check_scene(scene)
    boxes = {vid: scene.vehicles[k] for k, vid in enumerate(vehicle_ids)}
    opv2v_boxes = {vid: _box_to_opv2v(box, convention) for vid, box in boxes.items()}

    scenario_dir = Path(root) / split / scenario
    scenario_dir.mkdir(parents=True, exist_ok=True)
    for agent in scene.agents:  # the point cloud, the images, then the yaml: a listed yaml means a complete frame
        agent_dir = scenario_dir / str(agent.agent_id)
        agent_dir.mkdir(exist_ok=True)
        write_bytes(agent_dir / f"{ts}.pcd", _pcd_bytes(agent.lidar))
        doc = _pose_keys(agent, ego_speeds)
        _write_cameras(agent_dir, ts, agent, doc)
        doc.update(_scene_keys(scene, agent, vehicle_ids, boxes, opv2v_boxes))
        write_bytes(agent_dir / f"{ts}.yaml", _dump_yaml(doc))
    write_bytes(scenario_dir / MAP_FILE, _dump_yaml(_map_dict(scene.road_map)))
    return scenario_dir


def write_split(
    scenes: Iterable[Scene], root, split: str, *, center_convention: CenterConvention = "opencood"
) -> list[tuple[str, str]]:
    """Write every scene with :func:`write_scene` (default scenario names, its ``center_convention``).

    Scenes sharing a ``scene_id`` become timestamps of one scenario and must
    share its road map. Returns the ``(scenario, timestamp)`` pairs written.
    """
    _check_center_convention(center_convention)
    scenes = list(scenes)
    keys: list[tuple[str, str]] = []
    maps: dict[str, RoadMap] = {}
    for scene in scenes:  # check everything before writing anything
        scenario = default_scenario_name(scene)
        key = (scenario, _timestamp_str(int(scene.timestamp)))
        if key in keys:
            raise ValueError(f"two scenes have scene_id {scene.scene_id} and timestamp {scene.timestamp}")
        keys.append(key)
        first = maps.setdefault(scenario, scene.road_map)
        if first is not scene.road_map and any(
            not np.array_equal(getattr(first, f), getattr(scene.road_map, f)) for f in ("roads", "lanes", "buildings")
        ):
            raise ValueError(f"scenes of scenario {scenario} (scene_id {scene.scene_id}) have different road maps")
    for scene, (scenario, _) in zip(scenes, keys):
        write_scene(scene, root, split, scenario, center_convention=center_convention)
    return keys


def write_sequence(
    seq: SceneSequence,
    root,
    split: str,
    scenario: str | None = None,
    *,
    center_convention: CenterConvention = "opencood",
) -> Path:
    """Write ``seq`` as one OPV2V scenario (default name ``f"{scene_id:06d}"``), one timestamp per frame;
    returns the scenario folder.

    Frame n is :meth:`SceneSequence.scene` of every CAV's n-th capture, written by
    :func:`write_scene` under the ego's capture time in milliseconds (``000000``,
    ``000100``, ...), so the scenario's timestamps sort in capture order, 10 Hz
    apart, as OPV2V's do. Each CAV's ``ego_speed`` is its speed in km/h. The
    other CAVs' capture-clock phases are not recorded: every yaml of a frame
    lists the vehicles where they are at the ego's capture time.
    """
    speeds = np.hypot(seq.velocity[:, 0], seq.velocity[:, 1]) * 3.6
    ego_speeds = {int(seq.vehicle_ids[a]): float(speeds[a]) for a in seq.agents}
    out = None
    for n in range(seq.num_frames):
        scene = seq.scene([n] * seq.num_agents)
        out = write_scene(scene, root, split, scenario, ego_speeds=ego_speeds, center_convention=center_convention)
    if out is None:
        raise ValueError(f"sequence {seq.scene_id} has no frames")
    return out
