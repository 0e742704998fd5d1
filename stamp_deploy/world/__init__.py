"""The simulated collaborative world: the embedded default data of stamp.

Scenes (roads, buildings, traffic, 2-5 connected agents) -> LiDAR and camera
sensors -> per-agent labels; generated datasets are safetensors shards, and
the OPV2V layout is read and written by :mod:`stamp_deploy.world.opv2v`.
"""

DEFAULT_HALF_EXTENT = 32.0  # metres: default square label extent around each agent (64 m x 64 m)
