"""Reading one agent's frame (``timestamp.yaml``, ``.pcd``, camera PNGs) into a checked record.

Every problem raises :class:`OPV2VFormatError` naming the file; the yaml keys
are described in ``docs/formats/opv2v.md``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from .conventions import _OPENCV_TO_UE4, _box_from_opv2v
from .layout import _ID_RE, OPV2VFormatError, _read_bytes
from .pcd import read_pcd

# --------------------------------------------------------------------------- yaml

_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Loader(_BaseLoader):  # type: ignore[misc, valid-type]
    """Safe loader that also reads floats without a dot (``1e-05``) as floats."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _load_yaml(path: Path, what: str = "yaml file") -> dict:
    raw = _read_bytes(path, what)
    try:
        data = yaml.load(raw, Loader=_Loader)
    except Exception as exc:  # yaml errors, bad dates, deep nesting: all mean "malformed"
        detail = " ".join(str(exc).split())
        raise OPV2VFormatError(f"{path}: malformed yaml: {detail}") from None
    if not isinstance(data, dict):
        raise OPV2VFormatError(f"{path}: malformed yaml: expected a mapping at top level, got {type(data).__name__}")
    return data


# --------------------------------------------------------------------------- values


def _floats(path: Path, value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise OPV2VFormatError(f"{path}: {what} must be numbers of shape {shape}, got {str(value)[:80]}") from None
    if arr.shape != shape:
        raise OPV2VFormatError(f"{path}: {what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise OPV2VFormatError(f"{path}: {what} has non-finite values")
    return arr


def _parse_id(path: Path, key: Any, what: str) -> int:
    if isinstance(key, bool):
        raise OPV2VFormatError(f"{path}: {what} {key!r} is not an integer id")
    if isinstance(key, int):
        return key
    if isinstance(key, str) and _ID_RE.fullmatch(key.strip()):
        return int(key)
    raise OPV2VFormatError(f"{path}: {what} {key!r} is not an integer id")


# --------------------------------------------------------------------------- yaml keys


def _parse_pose(path: Path, doc: dict) -> np.ndarray:
    if "lidar_pose" not in doc:
        raise OPV2VFormatError(f"{path}: no 'lidar_pose' key")
    value = doc["lidar_pose"]
    if not isinstance(value, (list, tuple)) or len(value) != 6:
        got = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
        raise OPV2VFormatError(f"{path}: lidar_pose must be 6 numbers [x, y, z, roll, yaw, pitch], got {got}")
    return _floats(path, value, (6,), "lidar_pose")


def _parse_vehicle(path: Path, vid: int, entry: Any, convention: str) -> np.ndarray:
    what = f"vehicle {vid}"
    if not isinstance(entry, Mapping):
        raise OPV2VFormatError(f"{path}: {what} must be a mapping, got {type(entry).__name__}")
    for k in ("location", "angle", "extent"):
        if k not in entry:
            raise OPV2VFormatError(f"{path}: {what} has no '{k}'")
    location = _floats(path, entry["location"], (3,), f"{what} location")
    center = _floats(path, entry.get("center", [0.0, 0.0, 0.0]), (3,), f"{what} center")
    angle = _floats(path, entry["angle"], (3,), f"{what} angle")
    extent = _floats(path, entry["extent"], (3,), f"{what} extent")
    if np.any(extent < 0):
        raise OPV2VFormatError(f"{path}: {what} extent has negative half sizes")
    return _box_from_opv2v(location, center, angle, extent, convention)


def _parse_vehicles(path: Path, raw: Any, convention: str) -> dict[int, np.ndarray]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise OPV2VFormatError(f"{path}: 'vehicles' must be a mapping id -> box, got {type(raw).__name__}")
    out: dict[int, np.ndarray] = {}
    for key, entry in raw.items():
        vid = _parse_id(path, key, "vehicle id")
        out[vid] = _parse_vehicle(path, vid, entry, convention)
    return out


def _parse_cameras(path: Path, doc: dict) -> tuple[np.ndarray, np.ndarray]:
    intrinsics, extrinsics = [], []
    while f"camera{len(intrinsics)}" in doc:
        name = f"camera{len(intrinsics)}"
        cam = doc[name]
        if not isinstance(cam, Mapping):
            raise OPV2VFormatError(f"{path}: '{name}' must be a mapping, got {type(cam).__name__}")
        for k in ("intrinsic", "extrinsic"):
            if k not in cam:
                raise OPV2VFormatError(f"{path}: '{name}' has no '{k}'")
        intrinsics.append(_floats(path, cam["intrinsic"], (3, 3), f"{name} intrinsic"))
        extrinsics.append(_floats(path, cam["extrinsic"], (4, 4), f"{name} extrinsic") @ _OPENCV_TO_UE4)
    if not intrinsics:
        raise OPV2VFormatError(f"{path}: no 'camera0' entry")
    return np.stack(intrinsics), np.stack(extrinsics)


_ABSENT = object()  # marks "the yaml has no stamp_ego_box key"


def _parse_ego_box(path: Path, doc: dict) -> Any:
    """``stamp_ego_box``: a box, None (the agent is not a scene vehicle) or :data:`_ABSENT` (no such key)."""
    if "stamp_ego_box" not in doc:
        return _ABSENT
    raw_box = doc["stamp_ego_box"]
    return None if raw_box is None else _floats(path, raw_box, (7,), "stamp_ego_box")


def _parse_hits(path: Path, doc: dict) -> dict[int, int]:
    hits: dict[int, int] = {}
    raw_hits = doc.get("stamp_lidar_hits")
    if raw_hits is None:
        return hits
    if not isinstance(raw_hits, Mapping):
        raise OPV2VFormatError(f"{path}: 'stamp_lidar_hits' must be a mapping id -> count")
    for k, v in raw_hits.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise OPV2VFormatError(f"{path}: stamp_lidar_hits[{k!r}] must be a count >= 0, got {v!r}")
        hits[_parse_id(path, k, "stamp_lidar_hits id")] = v
    return hits


# --------------------------------------------------------------------------- images


def _read_image(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as img:
            img.load()
            mode, size = img.mode, img.size
            arr = np.asarray(img.convert("RGB") if mode == "RGBA" else img)
    except FileNotFoundError:
        raise OPV2VFormatError(f"{path}: missing camera image") from None
    except Exception as exc:  # PIL raises many kinds for corrupt files
        raise OPV2VFormatError(f"{path}: cannot decode camera image: {exc}") from None
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise OPV2VFormatError(
            f"{path}: camera image has wrong shape {arr.shape} ({mode} {size[0]}x{size[1]}); expected (H, W, 3) RGB"
        )
    return arr


def _read_images(agent_dir: Path, ts: str, n: int) -> np.ndarray:
    images = []
    for c in range(n):
        path = agent_dir / f"{ts}_camera{c}.png"
        img = _read_image(path)
        if images and img.shape != images[0].shape:
            raise OPV2VFormatError(
                f"{path}: camera image has wrong shape {img.shape}; camera0 of this agent is {images[0].shape}"
            )
        images.append(img)
    return np.stack(images)


# --------------------------------------------------------------------------- one agent


@dataclass
class _AgentRecord:
    agent_id: int
    yaml_path: Path
    doc: dict
    pose: np.ndarray
    vehicles: dict[int, np.ndarray]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    ego_box: Any  # np.ndarray, None (not a scene vehicle) or _ABSENT
    hits: dict[int, int]
    points: np.ndarray
    images: np.ndarray


def _read_agent(agent_id: int, agent_dir: Path, ts: str, load_images: bool, convention: str) -> _AgentRecord:
    """One agent's frame; ``convention`` places the vehicle box centres (:data:`.conventions.CENTER_CONVENTIONS`)."""
    ypath = agent_dir / f"{ts}.yaml"
    doc = _load_yaml(ypath)
    pose = _parse_pose(ypath, doc)
    vehicles = _parse_vehicles(ypath, doc.get("vehicles"), convention)
    intrinsics, extrinsics = _parse_cameras(ypath, doc)
    ego_box = _parse_ego_box(ypath, doc)
    hits = _parse_hits(ypath, doc)
    points = read_pcd(agent_dir / f"{ts}.pcd")
    if load_images:
        images = _read_images(agent_dir, ts, len(intrinsics))
    else:
        images = np.zeros((len(intrinsics), 0, 0, 3), dtype=np.uint8)
    return _AgentRecord(agent_id, ypath, doc, pose, vehicles, intrinsics, extrinsics, ego_box, hits, points, images)
