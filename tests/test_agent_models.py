"""Agent models end to end: interface, training (resumable, deterministic), zoo cards, evaluation."""

import json
import shutil

import numpy as np
import pytest
import torch

from stamp_deploy.models.agent import AgentModel, check_agent_model, ego_only
from stamp_deploy.models.runner import evaluate_model
from stamp_deploy.models.train import TrainRecipe, train_model
from stamp_deploy.world.dataset import SceneShards
from stamp_deploy.world.loader import collate_scenes
from stamp_deploy.zoo.build import build_model
from stamp_deploy.zoo.definitions import DEFINITIONS
from stamp_deploy.zoo.registry import ZooError, list_cards, load_card, load_model
from stamp_deploy.zoo.resolve import resolve_agent
from stamp_deploy.zoo.trainer import architecture_of, train_entry


@pytest.fixture(scope="module")
def scenes(tiny_dataset):
    return SceneShards(tiny_dataset, "test")[:4]


@pytest.mark.parametrize("name", list(DEFINITIONS))
def test_every_zoo_definition_builds_and_runs(name, scenes):
    torch.manual_seed(0)
    model = build_model(name, architecture_of(name))
    check_agent_model(model)
    batch = collate_scenes(scenes[:2])
    feats = model.encode(batch)
    assert feats.shape == (batch.num_agents, *model.feature_spec.shape)
    fused = model.fuse(feats, batch)
    assert fused.shape == (2, *model.feature_spec.shape)
    total, parts = model.loss(model.decode(fused), batch)
    total.backward()
    assert torch.isfinite(total) and parts
    assert len(model.predict(model(batch, collaborate=False))) == 2


def test_ego_only_keeps_each_scenes_first_agent(scenes):
    batch = collate_scenes(scenes[:3])
    solo = ego_only(batch)
    assert solo.record_len.tolist() == [1, 1, 1]
    starts = (torch.cumsum(batch.record_len, 0) - batch.record_len).tolist()
    torch.testing.assert_close(solo.lidar_pose, batch.lidar_pose[starts])
    for k, s in enumerate(starts):
        torch.testing.assert_close(solo.points[solo.points[:, 0] == k, 1:], batch.points[batch.points[:, 0] == s, 1:])


def test_training_resumes_to_the_same_weights(scenes, tmp_path):
    recipe = TrainRecipe(epochs=2, lr=1e-3, lr_step=1, batch_size=2, seed=4)
    arch = architecture_of("agent4-lidar-pillars-pyramid-dynamic")

    def fresh():
        torch.manual_seed(recipe.seed)
        return build_model("a4", arch)

    straight = fresh()
    hist = train_model(straight, scenes, recipe, tmp_path / "straight")
    assert [h["epoch"] for h in hist["history"]] == [1, 2]

    # "interrupted" after epoch 1: a 1-epoch run on the same folder, then the full recipe resumes it
    interrupted = fresh()
    train_model(interrupted, scenes, TrainRecipe(**{**recipe.to_dict(), "epochs": 1}), tmp_path / "resumed-1")
    shutil.copytree(tmp_path / "resumed-1", tmp_path / "resumed")
    state = json.loads((tmp_path / "resumed" / "state.json").read_text())
    state["recipe"] = recipe.to_dict()
    (tmp_path / "resumed" / "state.json").write_text(json.dumps(state))
    resumed = fresh()
    train_model(resumed, scenes, recipe, tmp_path / "resumed")
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="another recipe"):
        train_model(fresh(), scenes, TrainRecipe(epochs=3), tmp_path / "straight")


def test_zoo_entry_is_published_with_a_checked_digest(tiny_dataset, tmp_path):
    zoo = tmp_path / "zoo"
    card = train_entry(
        "agent4-lidar-pillars-pyramid-dynamic",
        tiny_dataset,
        zoo,
        tmp_path / "work",
        TrainRecipe(epochs=1, lr_step=1),
        train_samples=2,
        test_samples=3,
    )
    assert card.weights.startswith(f"{card.name}-{card.sha256[:8]}")
    listed = [c.summary() for c in list_cards(zoo)]
    assert (
        listed[0]["name"] == card.name and listed[0]["kind"] == "agent" and listed[0]["feature_spec"]["channels"] == 96
    )
    again = load_card(card.name, zoo)
    assert again.metrics["collab"].keys() == {"sigma=0.0", "sigma=0.2", "sigma=0.4"}
    assert again.recipe["data"]["train_samples"] == 2 and again.training["wall_s"] > 0
    model = load_model(card.name, zoo)
    assert model.main_metric == "iou/vehicle"
    # a flipped byte in the weights is refused before loading
    w = card.weights_path
    raw = bytearray(w.read_bytes())
    raw[-1] ^= 0xFF
    w.write_bytes(bytes(raw))
    with pytest.raises(ZooError, match="does not match the card"):
        load_model(card.name, zoo)
    with pytest.raises(ZooError, match="no zoo entry named 'nope'"):
        load_card("nope", zoo)
    (zoo / "broken.json").write_text("{")
    with pytest.raises(ZooError, match="broken.json: malformed card"):
        list_cards(zoo)


class _TinyUserModel(AgentModel):
    """A model that exists only in this test: its own FeatureSpec, parts from the library."""


def make_user_model():
    from stamp_deploy.models.encoders import PointPillarsEncoder
    from stamp_deploy.models.fusion import MaxFusion
    from stamp_deploy.models.heads import DynamicSegmentationHead
    from stamp_deploy.spec import FeatureSpec

    spec = FeatureSpec.square(16, 32, 32.0)
    torch.manual_seed(0)
    return _TinyUserModel(
        "user",
        "lidar",
        "dynamic_seg",
        spec,
        PointPillarsEncoder(spec, backbone_channels=(16, 16)),
        MaxFusion(),
        DynamicSegmentationHead(spec),
    )


def not_a_model():
    return object()


def test_user_model_by_import_path_is_evaluated_like_a_zoo_model(scenes):
    model = resolve_agent(f"{__name__}:make_user_model")
    solo = evaluate_model(model, scenes, collaborate=False)
    noisy = evaluate_model(model, scenes, collaborate=True, sigma=0.4)
    assert set(solo) == set(noisy) and "iou/vehicle" in solo
    with pytest.raises(ValueError, match="does not implement the agent-model interface: missing"):
        resolve_agent(f"{__name__}:not_a_model")
    with pytest.raises(ValueError, match="cannot import module"):
        resolve_agent("no_such_pkg.mod:factory")


def test_pose_noise_changes_collaboration_but_not_solo(scenes):
    torch.manual_seed(0)
    model = build_model("protocol", architecture_of("protocol"))
    batch = collate_scenes(scenes[:2])
    from stamp_deploy.geometry.pose import PoseNoise
    from stamp_deploy.models.runner import noisy_poses

    clean = model.fuse(model.encode(batch), batch)
    noisy = model.fuse(model.encode(batch), batch, noisy_poses(batch, PoseNoise(0.4, seed=1)))
    assert not torch.allclose(clean, noisy)
    np.testing.assert_array_equal(noisy_poses(batch, PoseNoise(0.0)), batch.lidar_pose.numpy())


def test_unaligned_neighbour_features_are_resized_into_the_ego_spec(scenes):
    from stamp_deploy.models.runner import scene_features

    torch.manual_seed(0)
    ego = build_model("protocol", architecture_of("protocol"))
    other = build_model("agent1-lidar-voxel-attn-det", architecture_of("agent1-lidar-voxel-attn-det"))
    batch = collate_scenes(scenes[:2])
    mixed = scene_features(ego, batch, other)
    own = ego.encode(batch)
    assert mixed.shape == own.shape
    egos = (torch.cumsum(batch.record_len, 0) - batch.record_len).tolist()
    torch.testing.assert_close(mixed[egos], own[egos])
    others = [i for i in range(batch.num_agents) if i not in egos]
    assert not torch.allclose(mixed[others], own[others])
    r = evaluate_model(ego, scenes[:2], collaborate=True, neighbour_model=other)
    assert "ap@0.5" in r
