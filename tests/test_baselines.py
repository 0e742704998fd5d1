"""The paper's baselines (late fusion, HEAL-style backward alignment, end-to-end) and the two comparison benches."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stamp_deploy.baselines.backward import train_backward
from stamp_deploy.baselines.end_to_end import build_end_to_end, rotation_types, train_end_to_end
from stamp_deploy.baselines.late import boxes_to_ego, late_fusion
from stamp_deploy.evaluate.comparison import column_types
from stamp_deploy.models.train import TrainRecipe
from stamp_deploy.world.dataset import SceneShards, dataset_dir
from stamp_deploy.world.simulate import WorldConfig
from stamp_deploy.zoo.build import build_model
from stamp_deploy.zoo.trainer import architecture_of, train_entry

STAMP = str(Path(sys.executable).with_name("stamp"))
A1, LIDAR, CAMERA = "protocol", "agent1-lidar-voxel-attn-det", "agent5-camera-lss-small-det"
ONE_EPOCH = TrainRecipe(epochs=1, lr_step=1)


def _pose(x, y, yaw_deg):
    return np.array([x, y, 0.0, 0.0, yaw_deg, 0.0])


def test_late_fusion_moves_boxes_into_the_ego_frame_and_merges_them():
    ego, nbr, far = _pose(0, 0, 0), _pose(10, 0, 90), _pose(100, 0, 0)
    seen_by_nbr = np.array([[5.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0]])  # 5 m ahead of a neighbour facing the ego's +y
    moved = boxes_to_ego(seen_by_nbr, nbr, ego)
    np.testing.assert_allclose(moved[0, :3], [10.0, 5.0, -1.0], atol=1e-9)
    assert moved[0, 6] == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(moved[0, 3:6], seen_by_nbr[0, 3:6])
    own = (
        np.array([[10.2, 5.1, -1.0, 4.5, 1.9, 1.6, np.pi / 2], [-5.0, 3.0, -1.0, 4.5, 1.9, 1.6, 0.3]]),
        np.array([0.6, 0.8]),
    )
    beyond = (np.array([[0.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0]]), np.array([0.99]))  # 100 m away: out of range
    boxes, scores = late_fusion([own, (seen_by_nbr, np.array([0.9])), beyond], np.stack([ego, nbr, far]), nms_iou=0.15)
    np.testing.assert_allclose(scores, [0.9, 0.8])  # the ego's weaker duplicate of the neighbour's box is suppressed
    np.testing.assert_allclose(boxes[0, :2], [10.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(boxes[1, :2], [-5.0, 3.0])
    # boxes moved outside the ego's evaluated extent are dropped (the ground truth does not reach there)
    from stamp_deploy.spec import FeatureSpec

    far_box = (
        np.array([[40.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0]]),
        np.array([0.95]),
    )  # 50 m ahead of the neighbour = 10, 40 for the ego
    kept = late_fusion([own, far_box], np.stack([ego, nbr]), nms_iou=0.15, extent=FeatureSpec.square(8, 16, 32.0))[1]
    np.testing.assert_allclose(kept, [0.8, 0.6])
    # a neighbour's detection of the ego itself is dropped (10 m ahead of it is where the ego stands), its other boxes kept
    of_ego = np.array([[0.3, 10.2, -1.0, 4.5, 1.9, 1.6, 0.1], *seen_by_nbr])
    boxes, scores = late_fusion(
        [(np.zeros((0, 7)), np.zeros(0)), (of_ego, np.array([0.95, 0.9]))], np.stack([ego, nbr]), nms_iou=0.15
    )
    np.testing.assert_allclose(scores, [0.9])
    np.testing.assert_allclose(boxes[0, :2], [10.0, 5.0], atol=1e-9)
    # pose noise moves the neighbour's boxes with it
    noisy = late_fusion([own, (seen_by_nbr, np.array([0.9]))], np.stack([ego, _pose(10.4, 0, 90)]), nms_iou=0.15)[0]
    assert noisy[0, 0] == pytest.approx(10.4)


def test_columns_add_one_agent_type_at_a_time():
    names = ["a1", "a2", "a3"]
    assert column_types(names, 1, 3, 5) == ["a1"] * 3
    assert column_types(names, 2, 3, 0) == ["a1", "a2", "a2"]
    assert column_types(names, 3, 4, 1) == ["a1", "a3", "a2", "a3"]


@pytest.fixture(scope="module")
def scenes(tiny_zoo):
    return SceneShards(dataset_dir(tiny_zoo["root"], WorldConfig(), 0), "train")[:4]


def _state(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_heal_style_alignment_trains_only_the_new_encoder(scenes, tmp_path):
    torch.manual_seed(0)
    base, agent = build_model(A1, architecture_of(A1)), build_model(LIDAR, architecture_of(LIDAR))
    base_before, agent_before = _state(base), _state(agent)
    encoder, record = train_backward(base, agent, LIDAR, scenes[:2], ONE_EPOCH, tmp_path / "heal", data={"test": 1})
    for (
        k,
        v,
    ) in base.state_dict().items():  # fusion, decoder (and the base's own encoder), BatchNorm statistics included
        assert torch.equal(v, base_before[k]), k
    for k, v in agent.state_dict().items():  # the agent's own model is left as it was
        assert torch.equal(v, agent_before[k]), k
    changed = [k for k, v in encoder.encoder.state_dict().items() if not torch.equal(v, agent_before[f"encoder.{k}"])]
    assert changed and encoder.feature_spec == base.feature_spec and encoder.native == agent.feature_spec
    assert record["trained_parameters"] == sum(p.numel() for p in encoder.parameters())
    assert (tmp_path / "heal" / "weights.safetensors").exists() and not list((tmp_path / "heal").glob(".checkpoint-*"))
    again, rec2 = train_backward(
        base, agent, LIDAR, scenes[:2], ONE_EPOCH, tmp_path / "heal", data={"test": 1}
    )  # loaded
    assert rec2 == record and all(
        torch.equal(a, b) for a, b in zip(again.state_dict().values(), encoder.state_dict().values())
    )


def test_end_to_end_training_touches_every_encoder_and_the_shared_layers(scenes, tmp_path):
    torch.manual_seed(0)
    names = [A1, LIDAR, CAMERA]
    agents = {n: build_model(n, architecture_of(n)) for n in names}
    sample = [s for s in scenes if s.num_agents >= 3][:1] or scenes[:2]
    assert set(rotation_types(names, sample, 0)) == set(names)  # every encoder has a CAV in the batch
    before = _state(build_end_to_end(names, agents))
    model, record = train_end_to_end(names, agents, sample, ONE_EPOCH, tmp_path / "e2e", data={"test": 1})
    after = model.state_dict()
    for prefix in [f"encoders.{model.keys[n]}.encoder." for n in names] + ["collab.fusion.", "collab.head."]:
        keys = [k for k in after if k.startswith(prefix) and after[k].is_floating_point()]
        assert keys and any(not torch.equal(after[k], before[k]) for k in keys), f"{prefix} was not trained"
    assert record["trained_parameters"] == sum(p.numel() for p in model.parameters())


@pytest.fixture(scope="module")
def detection_zoo(tiny_zoo, tmp_path_factory):
    """The tiny zoo's protocol plus a LiDAR detection agent trained one epoch on two scenes (real, if weak)."""
    zoo = tmp_path_factory.mktemp("det-zoo")
    for f in Path(tiny_zoo["zoo"]).glob("protocol*"):
        shutil.copy(f, zoo / f.name)
    data = dataset_dir(tiny_zoo["root"], WorldConfig(), 0)
    train_entry(LIDAR, data, zoo, tiny_zoo["base"] / "work", ONE_EPOCH, train_samples=2, test_samples=2)
    return zoo


def _run(args, env):
    r = subprocess.run([STAMP, "bench", *args], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def test_bench_accuracy_and_efficiency_write_their_json_and_png(detection_zoo, tiny_zoo, tmp_path):
    env = {
        **os.environ,
        "STAMP_ZOO": str(detection_zoo),
        "STAMP_CACHE": str(tmp_path / "cache"),
        "OMP_NUM_THREADS": "1",
        "COLUMNS": "200",
    }
    root = str(tiny_zoo["root"])
    out = tmp_path / "out"
    _run(
        [
            "accuracy",
            "--agent",
            A1,
            "--agent",
            LIDAR,
            "--fits",
            str(tmp_path / "fits"),
            "--baselines",
            str(tmp_path / "baselines"),
            "--root",
            root,
            "--train-samples",
            "2",
            "--val-samples",
            "1",
            "--epochs",
            "1",
            "--fit-epochs",
            "1",
            "--fit-hidden",
            "8",
            "--fit-blocks",
            "1",
            "--samples",
            "2",
            "--noise",
            "0",
            "--noise",
            "0.4",
            "--json",
            str(out / "acc.json"),
            "--markdown",
            str(out / "acc.md"),
            "--plot",
            str(out / "acc.png"),
        ],
        env,
    )
    acc = json.loads((out / "acc.json").read_text())
    assert list(acc["results"]) == ["sigma=0.0", "sigma=0.4"]
    for block in acc["results"].values():
        assert list(block) == ["late fusion", "end-to-end", "HEAL-style", "STAMP"]
        assert all(list(cols) == ["A1", "+A2"] for cols in block.values())
    s0 = acc["results"]["sigma=0.0"]
    assert s0["STAMP"]["A1"] == s0["HEAL-style"]["A1"]  # both are the protocol = the base, alone among its own kind
    assert set(acc["checks"]) == {"stamp_vs_best_intermediate_sigma0", "stamp_vs_late_fusion_sigma0.4"}
    assert acc["training"]["STAMP"][A1]["wall_s"] == 0.0 and acc["training"]["HEAL-style"][LIDAR]["wall_s"] > 0
    assert "AP@0.5 +A2" in (out / "acc.md").read_text() and (out / "acc.png").read_bytes()[:4] == b"\x89PNG"

    _run(
        [
            "efficiency",
            "--agents",
            "2",
            "--width",
            "1",
            "--scenes",
            "2",
            "--model-epochs",
            "2",
            "--pair-epochs",
            "1",
            "--fit-hidden",
            "8",
            "--fit-blocks",
            "1",
            "--root",
            root,
            "--json",
            str(out / "eff.json"),
            "--plot",
            str(out / "eff.png"),
        ],
        env,
    )
    eff = json.loads((out / "eff.json").read_text())
    assert eff["agents"] == [A1, LIDAR] and eff["scenes"] == 2 and eff["encoder_width"] == 1
    c = eff["curves"]
    assert c["STAMP"]["seconds"][0] == pytest.approx(
        eff["one_time"]["protocol_or_base_s"] + eff["one_time"]["protocol_feature_cache_s"]
    )
    assert c["HEAL-style"]["seconds"][0] == pytest.approx(eff["one_time"]["protocol_or_base_s"])
    pa = eff["per_additional_agent"]["agents"][0]
    assert c["HEAL-style"]["seconds"][1] - c["HEAL-style"]["seconds"][0] == pytest.approx(pa["heal_s"])
    assert c["STAMP"]["seconds"][1] - c["STAMP"]["seconds"][0] == pytest.approx(pa["stamp_s"])
    assert c["end-to-end"]["seconds"][1] == pytest.approx(sum(c["end-to-end"]["from_scratch_seconds"]))
    assert c["STAMP (separate protocol)"]["parameters"][1] > c["STAMP"]["parameters"][1]
    measured = [
        eff["one_time"],
        *(r[k] for r in eff["per_agent"].values() for k in ("heal", "stamp") if k in r),
        *eff["end_to_end"].values(),
    ]
    assert (
        len({m["process"] for m in measured}) == len(measured) == 6
    )  # base, A1 pair, A2 HEAL + pair, e2e n=1, 2: a process each
    assert (out / "eff.png").read_bytes()[:4] == b"\x89PNG"


def test_bench_refuses_bad_input(tmp_path):
    r = subprocess.run([STAMP, "bench", "efficiency", "--agents", "9"], capture_output=True, text=True)
    assert r.returncode == 2 and "roster has 8 agents" in r.stderr
    r = subprocess.run([STAMP, "bench", "accuracy", "--agent", A1, "--samples", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--samples" in r.stderr


def test_efficiency_roster_widens_every_encoder_and_keeps_the_feature_spec():
    from stamp_deploy.baselines.roster import roster_architectures, variant, widened

    base, wide = roster_architectures(3), roster_architectures(3, width=2)
    assert list(wide) == [f"{n}x2" for n in base]
    lidar = widened(variant(LIDAR), 2)["encoder"]["args"]  # the zoo entry gives no arguments: the defaults are doubled
    assert lidar["conv3d_channels"] == [32, 64] and lidar["backbone_channels"] == [128, 256]
    assert widened(variant(CAMERA), 3)["encoder"]["args"]["image_channels"] == [24, 48, 96]
    for (name, a), b in zip(wide.items(), base.values()):
        assert a["feature_spec"] == b["feature_spec"]  # the same protocol-facing feature: the pairs are unchanged
        small, big = build_model(name, b), build_model(name, a)
        assert sum(p.numel() for p in big.encoder.parameters()) > 3 * sum(p.numel() for p in small.encoder.parameters())
    with pytest.raises(ValueError, match="width must be a positive integer"):
        widened(variant(A1), 0)
