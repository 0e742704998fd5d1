"""Read and write multi-agent scenes in the OPV2V folder layout (numpy only).

Layout::

    root/split/scenario/agent_id/timestamp.yaml
                                 timestamp.pcd
                                 timestamp_camera0.png .. timestamp_camera3.png
    root/split/scenario/scenario_map.yaml      (ours; optional)

``timestamp`` is a zero-padded decimal string (``000068``); ``agent_id`` is the
CAV's integer id (its vehicle id). Cameras are front, right-rear, left-rear,
back.

Per-frame yaml (the OPV2V keys this module reads and writes):

* ``lidar_pose`` ``[x, y, z, roll, yaw, pitch]`` (metres, degrees): LiDAR frame
  in the world (:func:`stamp_deploy.geometry.pose.x_to_world`). The writer also
  stores ``true_ego_pos`` and ``predicted_ego_pos`` (both equal to it) and
  ``ego_speed`` (0.0 unless given), as OPV2V does.
* ``vehicles``: ``{id: {location, center, angle, extent}}``, the objects around
  this CAV in world coordinates: ``location`` the vehicle origin, ``center`` the
  offset of the box centre from it in the vehicle frame, ``angle``
  ``[roll, yaw, pitch]`` in degrees, ``extent`` half sizes. The box centre is
  ``location + R(angle) @ center``. Following OPV2V, a CAV's own body is *not*
  in its own list, but every other CAV is. Our writer stores a box
  ``[x, y, z, l, w, h, yaw]`` as ``location = [x, y, z - h/2]`` (ground
  contact), ``center = [0, 0, h/2]``, ``extent = [l/2, w/2, h/2]``,
  ``angle = [0, degrees(yaw), 0]``; the reader inverts the general form.
* ``camera0`` .. ``camera3``: ``{cords, extrinsic, intrinsic}``.

Camera axes. ``stamp`` (``world/sample.py``) uses OpenCV camera axes (x right,
y down, z forward) and ``AgentFrame.camera_extrinsics`` maps camera points to
the LiDAR frame. OPV2V/CARLA extrinsics use UE4 camera axes (x forward, y right,
z up). A point ``p_cv`` has UE4 coordinates ``p_ue = A @ p_cv`` with
``A = [[0, 0, 1], [1, 0, 0], [0, -1, 0]]``, so the writer stores
``extrinsic = E_cv @ inv(A)`` and the reader returns ``E_cv = extrinsic @ A``
(both right-multiplications by the fixed axis permutation, exact in floating
point). UE4 axes are left-handed while our LiDAR and world frames are
right-handed, so the written extrinsic has determinant -1; for real CARLA data
(left-handed world, treated as given) it is the other way round. ``cords`` is
the camera pose in the world as ``[x, y, z, roll, yaw, pitch]`` of the camera
*body* frame (x along the optical axis, y left, z up): the rotation of
``x_to_world(lidar_pose) @ extrinsic`` with its y axis mirrored, so that
``x_to_world(cords)`` is a proper rotation whose yaw is the camera heading. The
reader never uses ``cords``.

Our own extra keys (all optional for the reader, which works on real OPV2V data
without them):

* ``stamp_scene_id`` (int): the Scene's ``scene_id``. Without it the id is
  ``int(scenario)`` for a decimal scenario name, else a stable 31-bit hash of
  the name (:func:`scenario_scene_id`).
* ``stamp_vehicle_ids``: the order of ``Scene.vehicles`` (else sorted ids).
* ``stamp_ego_box``: this CAV's own box ``[x, y, z, l, w, h, yaw]`` in the
  world, or null when the agent is not a scene vehicle. Without the key the CAV
  box is taken from another CAV's ``vehicles`` list when it appears there, else
  it is *approximated* by a default car of ``DEFAULT_CAR_SIZE`` (4.5 x 1.9 x
  1.6 m) at the LiDAR's x, y and yaw, standing on a ground assumed
  ``DEFAULT_LIDAR_HEIGHT`` below the LiDAR.
* ``stamp_lidar_hits``: ``{vehicle_id: count}``, the LiDAR points this agent
  put on each scene vehicle. Without it (or for ids it lacks) the count is the
  number of this agent's points inside the vehicle's box (a rotated-box test in
  the agent frame, yaw only).
* ``scenario_map.yaml`` in the scenario folder: ``roads``, ``lanes`` and
  ``buildings`` lists of the :class:`~stamp_deploy.world.sample.RoadMap`
  (world frame). Real OPV2V has no vector map; the reader then returns an
  empty RoadMap.

Point clouds are ``.pcd`` files (written binary, read binary or ascii, fields
in any order; x, y, z required, intensity optional and zero when missing;
``binary_compressed`` is refused). Points with non-finite x, y or z are
dropped on reading and a non-finite intensity reads as 0. Integer intensity
fields are cast to float32 unscaled.

``Scene.agents`` are the agent folders in numeric order; ``agents[0]`` is the
ego. Agents that have no file at all for a timestamp are skipped (logged);
any other problem with a frame (missing or malformed yaml, missing pose,
truncated or malformed point cloud, missing or malformed camera image) raises
:class:`OPV2VFormatError`, whose message names the file. Every file is
written atomically (a temporary file in the same folder, then ``os.replace``),
and the frame's yaml last, so a reader listing yaml files sees only complete
frames.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import operator
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from ..atomic import write_bytes
from ..geometry.pose import transform_boxes, x_to_world
from .sample import AgentFrame, RoadMap, Scene

__all__ = [
    "OPV2VFormatError",
    "OPV2VDataset",
    "DEFAULT_CAR_SIZE",
    "DEFAULT_LIDAR_HEIGHT",
    "MAP_FILE",
    "read_pcd",
    "write_pcd",
    "read_scene",
    "write_scene",
    "write_split",
    "list_frames",
    "scenario_scene_id",
    "default_scenario_name",
]

log = logging.getLogger(__name__)

DEFAULT_CAR_SIZE = (4.5, 1.9, 1.6)
"""Length, width, height (m) of a CAV whose own box is not recorded."""

DEFAULT_LIDAR_HEIGHT = 1.9
"""Assumed height (m) of the LiDAR above the ground for such a CAV."""

MAP_FILE = "scenario_map.yaml"

# p_ue = A @ p_cv  (OpenCV x right, y down, z forward -> UE4 x forward, y right, z up)
_OPENCV_TO_UE4 = np.array(
    [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
_MIRROR_Y = np.diag([1.0, -1.0, 1.0])

_TIMESTAMP_RE = re.compile(r"\d+")
_ID_RE = re.compile(r"-?\d+")
_MAX_HEADER_BYTES = 1 << 16


class OPV2VFormatError(ValueError):
    """A file of an OPV2V-layout dataset is missing or malformed (the message names it)."""


# --------------------------------------------------------------------------- yaml


_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_BaseDumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


class _Loader(_BaseLoader):  # type: ignore[misc, valid-type]
    """Safe loader that also reads floats without a dot (``1e-05``) as floats."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise OPV2VFormatError(f"{path}: missing {what}") from None
    except OSError as exc:
        raise OPV2VFormatError(f"{path}: cannot read {what}: {exc}") from None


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


def _dump_yaml(data: Mapping) -> bytes:
    return yaml.dump(data, Dumper=_BaseDumper, sort_keys=False, default_flow_style=None, width=1 << 16).encode()


# --------------------------------------------------------------------------- files


# --------------------------------------------------------------------------- PCD

_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0 or nl > _MAX_HEADER_BYTES:
            raise OPV2VFormatError(f"{path}: bad PCD header: no DATA line")
        try:
            line = raw[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise OPV2VFormatError(f"{path}: bad PCD header: not ASCII text (not a .pcd file?)") from None
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key not in _PCD_KEYS:
            raise OPV2VFormatError(f"{path}: bad PCD header: unknown line {line[:60]!r}")
        if key in header:
            raise OPV2VFormatError(f"{path}: bad PCD header: {key} given twice")
        header[key] = values
    return header, pos


def _header_ints(path: Path, header: dict, key: str, n: int | None = None) -> list[int]:
    values = header[key]
    try:
        ints = [int(v) for v in values]
    except ValueError:
        raise OPV2VFormatError(f"{path}: bad PCD header: {key} must be integers, got {' '.join(values)!r}") from None
    if n is not None and len(ints) != n:
        raise OPV2VFormatError(f"{path}: bad PCD header: {key} has {len(ints)} entries for {n} FIELDS")
    if any(i < 0 for i in ints):
        raise OPV2VFormatError(f"{path}: bad PCD header: negative {key}")
    return ints


def read_pcd(path) -> np.ndarray:
    """Read a ``.pcd`` point cloud as ``(N, 4)`` float32 ``x, y, z, intensity``.

    Accepts ``DATA binary`` and ``DATA ascii`` with the fields in any order
    (extra fields are ignored, a missing intensity reads as zeros). Rows with a
    non-finite x, y or z are dropped. Raises :class:`OPV2VFormatError` naming
    the file for a missing file, a bad header, truncated data or
    ``binary_compressed`` data (unsupported).
    """
    path = Path(path)
    raw = _read_bytes(path, "point cloud file")
    header, offset = _pcd_header(path, raw)
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise OPV2VFormatError(f"{path}: bad PCD header: no {key} line")
    fields = [f.lower() for f in header["FIELDS"]]
    nf = len(fields)
    if nf == 0:
        raise OPV2VFormatError(f"{path}: bad PCD header: empty FIELDS")
    sizes = _header_ints(path, header, "SIZE", nf)
    types = [t.upper() for t in header["TYPE"]]
    if len(types) != nf:
        raise OPV2VFormatError(f"{path}: bad PCD header: TYPE has {len(types)} entries for {nf} FIELDS")
    counts = _header_ints(path, header, "COUNT", nf) if "COUNT" in header else [1] * nf
    if "POINTS" in header:
        pts = _header_ints(path, header, "POINTS")
        if len(pts) != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: POINTS must be one integer")
        n_points = pts[0]
    elif "WIDTH" in header and "HEIGHT" in header:
        w, h = _header_ints(path, header, "WIDTH"), _header_ints(path, header, "HEIGHT")
        if len(w) != 1 or len(h) != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: WIDTH and HEIGHT must be one integer each")
        n_points = w[0] * h[0]
    else:
        raise OPV2VFormatError(f"{path}: bad PCD header: no POINTS line")
    data_kind = " ".join(header["DATA"]).lower()
    if data_kind == "binary_compressed":
        raise OPV2VFormatError(
            f"{path}: PCD 'DATA binary_compressed' is unsupported; re-save the cloud as binary or ascii"
        )
    if data_kind not in ("binary", "ascii"):
        raise OPV2VFormatError(f"{path}: bad PCD header: unknown DATA {data_kind!r}")

    index: dict[str, int] = {}
    for name in ("x", "y", "z", "intensity"):
        where = [i for i, f in enumerate(fields) if f == name]
        if len(where) > 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} given twice")
        if not where:
            if name != "intensity":
                raise OPV2VFormatError(f"{path}: bad PCD header: no {name!r} field (FIELDS {' '.join(fields)})")
            continue
        if counts[where[0]] != 1:
            raise OPV2VFormatError(f"{path}: bad PCD header: field {name!r} must have COUNT 1")
        index[name] = where[0]

    out = np.zeros((n_points, 4), dtype=np.float32)
    if data_kind == "binary":
        dtype_fields = []
        for i, (t, s, c) in enumerate(zip(types, sizes, counts)):
            base = _PCD_TYPES.get((t, s))
            if base is None:
                raise OPV2VFormatError(f"{path}: bad PCD header: unsupported TYPE {t} with SIZE {s}")
            dtype_fields.append((f"f{i}", base) if c == 1 else (f"f{i}", base, (c,)))
        dtype = np.dtype(dtype_fields)
        need = n_points * dtype.itemsize
        have = len(raw) - offset
        if have < need:
            raise OPV2VFormatError(
                f"{path}: truncated PCD: POINTS {n_points} x {dtype.itemsize} bytes needs {need} bytes of data, "
                f"file has {have}"
            )
        records = np.frombuffer(raw, dtype=dtype, count=n_points, offset=offset)
        for col, name in enumerate(("x", "y", "z", "intensity")):
            if name in index:
                out[:, col] = records[f"f{index[name]}"]
    else:
        for t, s in zip(types, sizes):
            if (t, s) not in _PCD_TYPES:
                raise OPV2VFormatError(f"{path}: bad PCD header: unsupported TYPE {t} with SIZE {s}")
        try:
            tokens = raw[offset:].decode("ascii").split()
        except UnicodeDecodeError:
            raise OPV2VFormatError(f"{path}: malformed ascii PCD data: not ASCII text") from None
        width = sum(counts)
        if len(tokens) < n_points * width:
            raise OPV2VFormatError(
                f"{path}: truncated PCD: POINTS {n_points} x {width} values needs {n_points * width} values, "
                f"file has {len(tokens)}"
            )
        if len(tokens) > n_points * width:
            raise OPV2VFormatError(
                f"{path}: malformed ascii PCD data: {len(tokens)} values for POINTS {n_points} x {width}"
            )
        try:
            table = np.array(tokens, dtype=np.float64).reshape(n_points, width)
        except ValueError:
            raise OPV2VFormatError(f"{path}: malformed ascii PCD data: non-numeric value") from None
        starts = np.cumsum([0] + counts[:-1])
        for col, name in enumerate(("x", "y", "z", "intensity")):
            if name in index:
                out[:, col] = table[:, starts[index[name]]]
    keep = np.isfinite(out[:, :3]).all(axis=1)
    if not keep.all():
        out = out[keep]
    bad_i = ~np.isfinite(out[:, 3])
    if bad_i.any():
        out[bad_i, 3] = 0.0
    return out


def _pcd_bytes(points: np.ndarray, data: str = "binary") -> bytes:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    n = len(pts)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        "FIELDS x y z intensity\n"
        "SIZE 4 4 4 4\n"
        "TYPE F F F F\n"
        "COUNT 1 1 1 1\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        f"DATA {data}\n"
    ).encode("ascii")
    if data == "binary":
        return header + np.ascontiguousarray(pts, dtype="<f4").tobytes()
    if data == "ascii":
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts.tolist())
        return header + body.encode("ascii")
    raise ValueError(f"PCD data must be 'binary' or 'ascii', got {data!r}")


def write_pcd(path, points: np.ndarray, data: str = "binary") -> None:
    """Write ``(N, 4)`` (or ``(N, 3)``) points as a PCD v0.7 file, atomically.

    ``data`` is ``"binary"`` (default, exact float32) or ``"ascii"`` (9
    significant digits, which also round-trips float32 exactly).
    """
    write_bytes(Path(path), _pcd_bytes(points, data))


# --------------------------------------------------------------------------- geometry helpers


def _wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _rotation(roll: float, yaw: float, pitch: float) -> np.ndarray:
    return x_to_world([0.0, 0.0, 0.0, roll, yaw, pitch])[:3, :3]


def _pose_from_rotation(position: np.ndarray, rot: np.ndarray) -> list[float]:
    """[x, y, z, roll, yaw, pitch] (deg) whose ``x_to_world`` rotation is ``rot`` (proper rotation)."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, float(rot[2, 0])))))
    yaw = math.degrees(math.atan2(float(rot[1, 0]), float(rot[0, 0])))
    roll = math.degrees(math.atan2(-float(rot[2, 1]), float(rot[2, 2])))
    return [float(position[0]), float(position[1]), float(position[2]), roll, yaw, pitch]


def _camera_cords(lidar_pose: np.ndarray, extrinsic_ue: np.ndarray) -> list[float]:
    cam_to_world = x_to_world(lidar_pose) @ extrinsic_ue
    return _pose_from_rotation(cam_to_world[:3, 3], cam_to_world[:3, :3] @ _MIRROR_Y)


def _count_points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Number of ``points`` (N, >=3) inside each box (V, 7), same frame; yaw-only rotated-box test."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    counts = np.zeros(len(boxes), dtype=np.int32)
    if len(points) == 0 or len(boxes) == 0:
        return counts
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    for k, (x, y, z, length, width, height, yaw) in enumerate(boxes):
        radius = 0.5 * math.hypot(length, width)
        near = (np.abs(xyz[:, 0] - x) <= radius) & (np.abs(xyz[:, 1] - y) <= radius)
        near &= np.abs(xyz[:, 2] - z) <= 0.5 * height
        if not near.any():
            continue
        d = xyz[near]
        dx, dy = d[:, 0] - x, d[:, 1] - y
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        counts[k] = int(np.count_nonzero((np.abs(lx) <= 0.5 * length) & (np.abs(ly) <= 0.5 * width)))
    return counts


def _default_ego_box(lidar_pose: np.ndarray) -> np.ndarray:
    length, width, height = DEFAULT_CAR_SIZE
    x, y, z, _, yaw, _ = lidar_pose
    return np.array(
        [x, y, z - DEFAULT_LIDAR_HEIGHT + height / 2, length, width, height, float(_wrap_angle(math.radians(yaw)))]
    )


# --------------------------------------------------------------------------- naming


def default_scenario_name(scene: Scene) -> str:
    """The scenario folder :func:`write_scene` uses by default: ``f"{scene_id:06d}"``."""
    return f"{int(scene.scene_id):06d}"


def scenario_scene_id(scenario: str) -> int:
    """Scene id for a scenario folder without ``stamp_scene_id``.

    ``int(scenario)`` for a decimal name (our default names), else a stable
    31-bit hash of the name (e.g. OPV2V's ``2021_08_16_22_26_54``).
    """
    if _TIMESTAMP_RE.fullmatch(scenario) and int(scenario) < 2**63:
        return int(scenario)
    return int.from_bytes(hashlib.sha1(scenario.encode("utf-8")).digest()[:4], "big") & 0x7FFFFFFF


def _check_folder_name(kind: str, name: str) -> str:
    name = str(name)
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"{kind} must be a plain folder name, got {name!r}")
    return name


def _timestamp_str(timestamp) -> str:
    if isinstance(timestamp, str):
        if not _TIMESTAMP_RE.fullmatch(timestamp):
            raise ValueError(f"timestamp must be a decimal string like '000068', got {timestamp!r}")
        return timestamp
    try:
        t = operator.index(timestamp)
    except TypeError:
        raise TypeError(f"timestamp must be an int or a decimal string, got {type(timestamp).__name__}") from None
    if t < 0:
        raise ValueError(f"timestamp must be >= 0, got {t}")
    return f"{t:06d}"


def _agent_dirs(scenario_dir: Path) -> list[tuple[int, Path]]:
    try:
        entries = list(scenario_dir.iterdir())
    except FileNotFoundError:
        raise OPV2VFormatError(f"{scenario_dir}: no such scenario folder") from None
    except OSError as exc:
        raise OPV2VFormatError(f"{scenario_dir}: cannot list scenario folder: {exc}") from None
    agents = [(int(p.name), p) for p in entries if _ID_RE.fullmatch(p.name) and p.is_dir()]
    return sorted(agents)


# --------------------------------------------------------------------------- writer


def _box_to_opv2v(box: np.ndarray) -> dict:
    x, y, z, length, width, height, yaw = (float(v) for v in box)
    return {
        "location": [x, y, z - height / 2],
        "center": [0.0, 0.0, height / 2],
        "angle": [0.0, math.degrees(yaw), 0.0],
        "extent": [length / 2, width / 2, height / 2],
    }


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


def write_scene(
    scene: Scene,
    root,
    split: str,
    scenario: str | None = None,
    *,
    ego_speeds: Mapping[int, float] | None = None,
) -> Path:
    """Write ``scene`` as one OPV2V frame under ``root/split/scenario``; returns the scenario folder.

    ``scenario`` defaults to :func:`default_scenario_name` (``f"{scene_id:06d}"``);
    the timestamp is ``f"{scene.timestamp:06d}"``. One folder per agent, named
    by ``agent_id``. ``ego_speeds`` (agent id -> km/h) fills OPV2V's
    ``ego_speed`` key, 0.0 when not given. The scenario's road map goes to
    ``scenario_map.yaml`` (rewritten by every frame of the scenario).
    Existing files of the same frame are replaced.
    """
    split = _check_folder_name("split", split)
    scenario = _check_folder_name("scenario", default_scenario_name(scene) if scenario is None else scenario)
    ts = _timestamp_str(int(scene.timestamp))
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
    boxes = {vid: scene.vehicles[k] for k, vid in enumerate(vehicle_ids)}
    opv2v_boxes = {vid: _box_to_opv2v(box) for vid, box in boxes.items()}

    scenario_dir = Path(root) / split / scenario
    scenario_dir.mkdir(parents=True, exist_ok=True)
    for agent in scene.agents:
        agent_dir = scenario_dir / str(agent.agent_id)
        agent_dir.mkdir(exist_ok=True)
        write_bytes(agent_dir / f"{ts}.pcd", _pcd_bytes(agent.lidar))
        pose = [float(v) for v in agent.lidar_pose]
        doc: dict[str, Any] = {
            "lidar_pose": pose,
            "true_ego_pos": list(pose),
            "predicted_ego_pos": list(pose),
            "ego_speed": float((ego_speeds or {}).get(agent.agent_id, 0.0)),
        }
        for c in range(len(agent.camera_intrinsics)):
            write_bytes(agent_dir / f"{ts}_camera{c}.png", _png_bytes(agent.camera_images[c]))
            extrinsic_ue = agent.camera_extrinsics[c].astype(np.float64) @ _OPENCV_TO_UE4.T
            doc[f"camera{c}"] = {
                "cords": _camera_cords(agent.lidar_pose, extrinsic_ue),
                "extrinsic": extrinsic_ue.tolist(),
                "intrinsic": agent.camera_intrinsics[c].astype(np.float64).tolist(),
            }
        doc["vehicles"] = {vid: opv2v_boxes[vid] for vid in vehicle_ids if vid != agent.agent_id}
        doc["stamp_scene_id"] = int(scene.scene_id)
        doc["stamp_vehicle_ids"] = vehicle_ids
        own = boxes.get(agent.agent_id)
        doc["stamp_ego_box"] = None if own is None else [float(v) for v in own]
        doc["stamp_lidar_hits"] = {vid: int(h) for vid, h in zip(vehicle_ids, agent.lidar_hits.tolist())}
        write_bytes(agent_dir / f"{ts}.yaml", _dump_yaml(doc))
    write_bytes(scenario_dir / MAP_FILE, _dump_yaml(_map_dict(scene.road_map)))
    return scenario_dir


def write_split(scenes: Iterable[Scene], root, split: str) -> list[tuple[str, str]]:
    """Write every scene with :func:`write_scene` (default scenario names).

    Scenes sharing a ``scene_id`` become timestamps of one scenario and must
    share its road map. Returns the ``(scenario, timestamp)`` pairs written.
    """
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
        write_scene(scene, root, split, scenario)
    return keys


# --------------------------------------------------------------------------- reader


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


def _parse_pose(path: Path, doc: dict) -> np.ndarray:
    if "lidar_pose" not in doc:
        raise OPV2VFormatError(f"{path}: no 'lidar_pose' key")
    value = doc["lidar_pose"]
    if not isinstance(value, (list, tuple)) or len(value) != 6:
        got = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
        raise OPV2VFormatError(f"{path}: lidar_pose must be 6 numbers [x, y, z, roll, yaw, pitch], got {got}")
    return _floats(path, value, (6,), "lidar_pose")


def _parse_vehicles(path: Path, raw: Any) -> dict[int, np.ndarray]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise OPV2VFormatError(f"{path}: 'vehicles' must be a mapping id -> box, got {type(raw).__name__}")
    out: dict[int, np.ndarray] = {}
    for key, entry in raw.items():
        vid = _parse_id(path, key, "vehicle id")
        what = f"vehicle {vid}"
        if not isinstance(entry, Mapping):
            raise OPV2VFormatError(f"{path}: {what} must be a mapping, got {type(entry).__name__}")
        for k in ("location", "angle", "extent"):
            if k not in entry:
                raise OPV2VFormatError(f"{path}: {what} has no '{k}'")
        location = _floats(path, entry["location"], (3,), f"{what} location")
        center = _floats(path, entry.get("center", [0.0, 0.0, 0.0]), (3,), f"{what} center")
        roll, yaw, pitch = _floats(path, entry["angle"], (3,), f"{what} angle")
        extent = _floats(path, entry["extent"], (3,), f"{what} extent")
        if np.any(extent < 0):
            raise OPV2VFormatError(f"{path}: {what} extent has negative half sizes")
        rot = _rotation(roll, yaw, pitch)
        centre = location + rot @ center
        heading = math.atan2(rot[1, 0], rot[0, 0])
        out[vid] = np.array([*centre, *(2 * extent), float(_wrap_angle(heading))])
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


_FRAME_SUFFIXES = (".pcd", "_camera0.png", "_camera1.png", "_camera2.png", "_camera3.png")


_ABSENT = object()  # marks "the yaml has no stamp_ego_box key"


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


def _read_agent(agent_id: int, agent_dir: Path, ts: str, load_images: bool) -> _AgentRecord:
    ypath = agent_dir / f"{ts}.yaml"
    doc = _load_yaml(ypath)
    pose = _parse_pose(ypath, doc)
    vehicles = _parse_vehicles(ypath, doc.get("vehicles"))
    intrinsics, extrinsics = _parse_cameras(ypath, doc)
    ego_box: Any = _ABSENT
    if "stamp_ego_box" in doc:
        raw_box = doc["stamp_ego_box"]
        ego_box = None if raw_box is None else _floats(ypath, raw_box, (7,), "stamp_ego_box")
    hits: dict[int, int] = {}
    raw_hits = doc.get("stamp_lidar_hits")
    if raw_hits is not None:
        if not isinstance(raw_hits, Mapping):
            raise OPV2VFormatError(f"{ypath}: 'stamp_lidar_hits' must be a mapping id -> count")
        for k, v in raw_hits.items():
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise OPV2VFormatError(f"{ypath}: stamp_lidar_hits[{k!r}] must be a count >= 0, got {v!r}")
            hits[_parse_id(ypath, k, "stamp_lidar_hits id")] = v
    points = read_pcd(agent_dir / f"{ts}.pcd")
    if load_images:
        images = _read_images(agent_dir, ts, len(intrinsics))
    else:
        images = np.zeros((len(intrinsics), 0, 0, 3), dtype=np.uint8)
    return _AgentRecord(agent_id, ypath, doc, pose, vehicles, intrinsics, extrinsics, ego_box, hits, points, images)


def _read_scene(
    scenario_dir: Path, ts: str, load_images: bool, map_cache: dict[Path, RoadMap] | None
) -> Scene:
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

    records = [_read_agent(aid, agent_dir, ts, load_images) for aid, agent_dir in present]

    # Vehicle union: own boxes first (authoritative), then the yaml lists in agent order,
    # then a default box for a CAV recorded nowhere (real OPV2V data only).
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

    ego = records[0]
    raw_order = ego.doc.get("stamp_vehicle_ids")
    if isinstance(raw_order, list):
        order: list[int] = []
        for k in raw_order:
            vid = _parse_id(ego.yaml_path, k, "stamp_vehicle_ids entry")
            if vid in boxes and vid not in order:
                order.append(vid)
        order += sorted(set(boxes) - set(order))
    else:
        order = sorted(boxes)
    vehicles = np.array([boxes[v] for v in order], dtype=np.float64).reshape(-1, 7)
    vehicle_ids = np.array(order, dtype=np.int64)

    agent_frames = []
    for rec in records:
        counts = np.array([rec.hits.get(vid, 0) for vid in order], dtype=np.int32)
        missing = [k for k, vid in enumerate(order) if vid not in rec.hits]
        if missing:
            local = transform_boxes(vehicles[missing], np.linalg.inv(x_to_world(rec.pose)))
            counts[missing] = _count_points_in_boxes(rec.points, local)
        agent_frames.append(
            AgentFrame(
                agent_id=rec.agent_id,
                lidar_pose=rec.pose,
                lidar=rec.points,
                camera_images=rec.images,
                camera_intrinsics=rec.intrinsics,
                camera_extrinsics=rec.extrinsics,
                lidar_hits=counts,
            )
        )
    ego_path, ego_doc = ego.yaml_path, ego.doc

    raw_id = ego_doc.get("stamp_scene_id")
    if raw_id is not None:
        if isinstance(raw_id, bool) or not isinstance(raw_id, int):
            raise OPV2VFormatError(f"{ego_path}: stamp_scene_id must be an integer, got {raw_id!r}")
        scene_id = raw_id
    else:
        scene_id = scenario_scene_id(scenario_dir.name)

    if map_cache is None:
        road_map = _read_map(scenario_dir)
    else:
        if scenario_dir not in map_cache:
            map_cache[scenario_dir] = _read_map(scenario_dir)
        road_map = _copy_map(map_cache[scenario_dir])
    return Scene(
        scene_id=scene_id,
        timestamp=int(ts),
        road_map=road_map,
        vehicles=vehicles,
        vehicle_ids=vehicle_ids,
        agents=agent_frames,
    )


def read_scene(root, split: str, scenario: str, timestamp, *, load_images: bool = True) -> Scene:
    """Read one frame ``root/split/scenario/*/timestamp.*`` as a :class:`Scene`.

    ``timestamp`` is the file stem (``"000068"``) or an int (zero-padded to 6
    digits). With ``load_images=False`` the PNGs are not opened and each agent's
    ``camera_images`` is an empty ``(C, 0, 0, 3)`` array. Raises
    :class:`OPV2VFormatError` naming the offending file.
    """
    return _read_scene(Path(root) / split / scenario, _timestamp_str(timestamp), load_images, None)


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
        first = agents[0][1]
        stamps = [p.name[: -len(".yaml")] for p in first.iterdir() if p.name.endswith(".yaml")]
        stamps = sorted((s for s in stamps if _TIMESTAMP_RE.fullmatch(s)), key=lambda s: (int(s), s))
        frames.extend((scenario_dir.name, s) for s in stamps)
    return frames


class OPV2VDataset(Sequence):
    """The frames of one split as a plain sequence of :class:`Scene` (no torch).

    ``dataset[i]`` reads frame ``dataset.frames[i]`` from disk on every access;
    the scenario road maps are read once and cached.
    """

    def __init__(self, root, split: str, *, load_images: bool = True):
        self.root = Path(root)
        self.split = split
        self.load_images = bool(load_images)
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
        return _read_scene(self.root / self.split / scenario, ts, self.load_images, self._maps)

    def __repr__(self) -> str:
        return f"OPV2VDataset(root={str(self.root)!r}, split={self.split!r}, frames={len(self.frames)})"
