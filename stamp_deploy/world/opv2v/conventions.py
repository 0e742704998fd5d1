"""The geometric conventions of the OPV2V yaml: camera axes, vehicle boxes, poses, default CAV boxes.

Each encoding the writer uses stands here beside its inverse that the reader
uses; ``docs/formats/opv2v.md`` states them.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ...geometry.pose import x_to_world

__all__ = ["CENTER_CONVENTIONS", "CenterConvention", "DEFAULT_CAR_SIZE", "DEFAULT_LIDAR_HEIGHT"]

CenterConvention = Literal["opencood", "rotated"]
CENTER_CONVENTIONS: tuple[str, ...] = ("opencood", "rotated")
"""How a vehicle's ``center`` offset places its box centre: ``"opencood"`` (the default, the
field's reference loaders: ``location + center``, world axes) or ``"rotated"``
(``location + R(angle) @ center``, the offset in the vehicle's axes)."""

DEFAULT_CAR_SIZE = (4.5, 1.9, 1.6)
"""Length, width, height (m) of a CAV whose own box is not recorded."""

DEFAULT_LIDAR_HEIGHT = 1.9
"""Assumed height (m) of the LiDAR above the ground for such a CAV."""

# p_ue = A @ p_cv  (OpenCV x right, y down, z forward -> UE4 x forward, y right, z up)
_OPENCV_TO_UE4 = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
_MIRROR_Y = np.diag([1.0, -1.0, 1.0])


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


def _check_center_convention(value: str) -> str:
    """``value`` if it is one of :data:`CENTER_CONVENTIONS`, else a ValueError saying what each means."""
    if value not in CENTER_CONVENTIONS:
        raise ValueError(
            f"center_convention must be 'opencood' (box centre = location + center, the field's convention) "
            f"or 'rotated' (location + R(angle) @ center), got {value!r}"
        )
    return value


def _center_offset(center: np.ndarray, rot: np.ndarray, convention: str) -> np.ndarray:
    """The world vector from a vehicle's ``location`` to its box centre."""
    return np.asarray(center, dtype=np.float64) if convention == "opencood" else rot @ center


def _box_to_opv2v(box: np.ndarray, convention: str = "opencood") -> dict:
    """An OPV2V vehicle entry whose box, read by ``convention``, is ``box`` (the centre offset straight up)."""
    x, y, z, length, width, height, yaw = (float(v) for v in box)
    center = np.array([0.0, 0.0, height / 2])
    angle = [0.0, math.degrees(yaw), 0.0]
    location = np.array([x, y, z]) - _center_offset(center, _rotation(*angle), convention)
    return {
        "location": [float(v) for v in location],
        "center": center.tolist(),
        "angle": angle,
        "extent": [length / 2, width / 2, height / 2],
    }


def _box_from_opv2v(
    location: np.ndarray, center: np.ndarray, angle: np.ndarray, extent: np.ndarray, convention: str = "opencood"
) -> np.ndarray:
    """The box ``[x, y, z, l, w, h, yaw]`` of an OPV2V vehicle entry (the general form, any roll and pitch)."""
    roll, yaw, pitch = angle
    rot = _rotation(roll, yaw, pitch)
    centre = location + _center_offset(center, rot, convention)
    heading = math.atan2(rot[1, 0], rot[0, 0])
    return np.array([*centre, *(2 * extent), float(_wrap_angle(heading))])


def _default_ego_box(lidar_pose: np.ndarray) -> np.ndarray:
    length, width, height = DEFAULT_CAR_SIZE
    x, y, z, _, yaw, _ = lidar_pose
    return np.array(
        [x, y, z - DEFAULT_LIDAR_HEIGHT + height / 2, length, width, height, float(_wrap_angle(math.radians(yaw)))]
    )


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
