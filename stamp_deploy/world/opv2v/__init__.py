"""Read and write multi-agent scenes in the OPV2V folder layout (numpy and pypcd4, no torch).

``root/split/scenario/agent_id/timestamp.{yaml,pcd}`` plus ``timestamp_camera0.png``
.. ``timestamp_camera3.png``, and our optional ``scenario_map.yaml`` per scenario.
The layout, the yaml keys (OPV2V's and our ``stamp_*`` extras), the camera-axis
and box conventions (box centres by the field's ``location + center`` unless told
``center_convention="rotated"``) and the PCD encodings (read and written with
``pypcd4``) are described in ``docs/formats/opv2v.md``.

Modules: :mod:`.pcd` (PCD files), :mod:`.reader` (folders -> scenes, with
:mod:`.frame` for one agent's files), :mod:`.writer` (scenes -> folders),
:mod:`.layout` (error type, naming) and :mod:`.conventions` (axes, boxes, poses).
"""

from .conventions import CENTER_CONVENTIONS, DEFAULT_CAR_SIZE, DEFAULT_LIDAR_HEIGHT, CenterConvention
from .layout import MAP_FILE, OPV2VFormatError, default_scenario_name, scenario_scene_id
from .pcd import read_pcd, write_pcd
from .reader import OPV2VDataset, list_frames, read_scene, read_sequence
from .writer import write_scene, write_sequence, write_split

__all__ = [
    "OPV2VFormatError",
    "OPV2VDataset",
    "CENTER_CONVENTIONS",
    "CenterConvention",
    "DEFAULT_CAR_SIZE",
    "DEFAULT_LIDAR_HEIGHT",
    "MAP_FILE",
    "read_pcd",
    "write_pcd",
    "read_scene",
    "write_scene",
    "write_split",
    "read_sequence",
    "write_sequence",
    "list_frames",
    "scenario_scene_id",
    "default_scenario_name",
]
