"""Shared fixtures: small, fast world configurations and a tiny generated dataset."""

from __future__ import annotations

import pytest

from stamp_deploy.models.train import TrainRecipe
from stamp_deploy.world.camera import CameraConfig
from stamp_deploy.world.dataset import dataset_dir, generate_split
from stamp_deploy.world.lidar import LidarConfig
from stamp_deploy.world.scene import SceneConfig
from stamp_deploy.world.simulate import WorldConfig
from stamp_deploy.zoo.trainer import train_entry


@pytest.fixture(scope="session")
def small_world() -> WorldConfig:
    """A lighter sensor setup (fewer rays, smaller images) for quick tests."""
    return WorldConfig(SceneConfig(), LidarConfig(beams=16, azimuth_steps=360), CameraConfig(height=36, width=64))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, small_world):
    root = tmp_path_factory.mktemp("world")
    out = dataset_dir(root, small_world, seed=3)
    generate_split(out, "train", 3, small_world, seed=3, shard_size=2)
    generate_split(out, "test", 12, small_world, seed=3, shard_size=5, workers=2)
    return out


@pytest.fixture(scope="session")
def tiny_zoo(tmp_path_factory):
    """A protocol trained for one epoch on two scenes of the default world (real, if weak)."""
    base = tmp_path_factory.mktemp("cfa")
    data = dataset_dir(base / "data", WorldConfig(), 0)
    generate_split(data, "train", 4, WorldConfig(), seed=0)
    generate_split(data, "val", 2, WorldConfig(), seed=0)
    generate_split(data, "test", 2, WorldConfig(), seed=0)
    zoo = base / "zoo"
    train_entry("protocol", data, zoo, base / "work", TrainRecipe(epochs=1, lr_step=1), train_samples=2, test_samples=2)
    train_entry(
        "agent4-lidar-pillars-pyramid-dynamic",
        data,
        zoo,
        base / "work",
        TrainRecipe(epochs=1, lr_step=1),
        train_samples=2,
        test_samples=2,
    )
    return {"zoo": zoo, "root": base / "data", "base": base}


@pytest.fixture(scope="session")
def tiny_fit(tiny_zoo):
    """A real (if weak) fitted pair of the tiny zoo's agent4 against its protocol: a fit folder."""
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.cfa.job import fit_adapter

    out = tiny_zoo["base"] / "fits" / "agent4-lidar-pillars-pyramid-dynamic"
    fit_adapter(
        "agent4-lidar-pillars-pyramid-dynamic",
        "protocol",
        out,
        FitRecipe(epochs=1, hidden=16, blocks=1),
        train_samples=4,
        val_samples=2,
        root=tiny_zoo["root"],
        cache_root=tiny_zoo["base"] / "cache",
        zoo=tiny_zoo["zoo"],
    )
    return out
