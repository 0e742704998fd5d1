"""What the OPV2V reader and writer share: the error type, file and folder naming, constants.

See ``docs/formats/opv2v.md`` for the layout these names describe.
"""

from __future__ import annotations

import hashlib
import operator
import re
from pathlib import Path

from ..sample import Scene

__all__ = [
    "OPV2VFormatError",
    "MAP_FILE",
    "default_scenario_name",
    "scenario_scene_id",
]

MAP_FILE = "scenario_map.yaml"

_FRAME_SUFFIXES = (".pcd", "_camera0.png", "_camera1.png", "_camera2.png", "_camera3.png")
"""The files of one agent's frame besides its ``timestamp.yaml``."""

_TIMESTAMP_RE = re.compile(r"\d+")
_ID_RE = re.compile(r"-?\d+")


class OPV2VFormatError(ValueError):
    """A file of an OPV2V-layout dataset is missing or malformed (the message names it)."""


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise OPV2VFormatError(f"{path}: missing {what}") from None
    except OSError as exc:
        raise OPV2VFormatError(f"{path}: cannot read {what}: {exc}") from None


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
