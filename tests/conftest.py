"""Shared fixtures: small, fast world configurations and a tiny generated dataset."""

from __future__ import annotations

import pytest

from stamp_deploy.world.camera import CameraConfig
from stamp_deploy.world.lidar import LidarConfig
from stamp_deploy.world.scene import SceneConfig
from stamp_deploy.world.simulate import WorldConfig


@pytest.fixture(scope="session")
def small_world() -> WorldConfig:
    """A lighter sensor setup (fewer rays, smaller images) for quick tests."""
    return WorldConfig(SceneConfig(), LidarConfig(beams=16, azimuth_steps=360), CameraConfig(height=36, width=64))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, small_world):
    from stamp_deploy.world.dataset import dataset_dir, generate_split

    root = tmp_path_factory.mktemp("world")
    out = dataset_dir(root, small_world, seed=3)
    generate_split(out, "train", 3, small_world, seed=3, shard_size=2)
    generate_split(out, "test", 12, small_world, seed=3, shard_size=5, workers=2)
    return out
