"""Agent packs: a vehicle's own fusion layer + decoder exported to ONNX, verified, and run by the engine."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stamp_deploy.export.agent_pack import agent_parity_report, export_agent_pack
from stamp_deploy.models.fusion import AttentionFusion, MaxFusion, PyramidFusion
from stamp_deploy.pack.integrity import check_agent_pack, require_intact
from stamp_deploy.pack.manifest import PackError, pack_kind
from stamp_deploy.runtime.engine import Engine, EngineError
from stamp_deploy.zoo.registry import load_model

A1 = "agent1-lidar-voxel-attn-det"  # attention fusion, detection (shipped zoo)
A4 = "agent4-lidar-pillars-pyramid-dynamic"  # pyramid fusion, segmentation (tiny zoo)
STAMP = str(Path(sys.executable).with_name("stamp"))


@pytest.mark.parametrize(
    "fusion",
    [
        MaxFusion(8),
        AttentionFusion(8),
        AttentionFusion(8, projection=True, key_channels=4),
        PyramidFusion(8, level_channels=(8, 8), level_blocks=(1, 1)),
    ],
)
def test_one_scene_form_equals_the_batched_form(fusion):
    torch.manual_seed(0)
    fusion.eval()
    x = torch.randn(3, 8, 16, 16)
    x[2, :, :5] = 0  # a neighbour's uncovered area
    with torch.no_grad():
        torch.testing.assert_close(fusion(x, None), fusion(x, torch.tensor([3])))


@pytest.fixture(scope="module")
def packs(tiny_zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("agent-packs")
    export_agent_pack(A1, out / A1, root=tiny_zoo["root"])
    export_agent_pack(A4, out / A4, root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    return {A1: (out / A1, load_model(A1)), A4: (out / A4, load_model(A4, tiny_zoo["zoo"]))}


@pytest.mark.parametrize("name", [A1, A4])
def test_engine_runs_the_agents_fusion_and_decoder_like_torch_for_any_agent_count(packs, name):
    path, model = packs[name]
    model.eval()
    engine = Engine()
    session = engine.load_agent(path)
    assert pack_kind(path) == "agent" and session.manifest.agent.ref == name
    spec = model.feature_spec
    rng = np.random.default_rng(1)
    for n in (1, 2, 5):
        x = rng.standard_normal((n, *spec.shape), dtype=np.float32)
        x[1:, :, : spec.height // 2] = 0
        got = engine.fuse_decode(x)
        with torch.no_grad():  # the batched torch path, with neighbours as the fusion layer sees them
            ref = model.decode(model.fusion(torch.from_numpy(x), torch.tensor([n])))
        assert list(got) == list(ref)
        for k in ref:
            np.testing.assert_allclose(got[k], ref[k].numpy(), atol=1e-4, rtol=0)


def test_golden_samples_are_a_real_scene_and_the_ego_alone(packs):
    path, _ = packs[A1]
    manifest = require_intact(path, agent=True)
    assert manifest.golden.samples == 2
    assert manifest.model.input.shape[0] == -1 and manifest.model.max_agents >= 8
    assert all(d["max_abs"] <= 1e-4 for d in manifest.parity["checks"].values())
    report = agent_parity_report(path, manifest)
    assert report["ok"] and report["torch"] == "rebuilt from the zoo"
    assert any(k.startswith("golden 1 (1 agents)") for k in report["checks"])


def test_verify_cli_checks_agent_packs_and_refuses_a_changed_graph(packs, tmp_path):
    path, _ = packs[A4]
    r = subprocess.run([STAMP, "verify", str(path), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["kind"] == "agent"
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    data = bytearray((bad / "fusion_decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "fusion_decoder.onnx").write_bytes(bytes(data))
    r = subprocess.run([STAMP, "verify", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "fusion_decoder.onnx: sha256 does not match the manifest" in r.stdout
    assert "Traceback" not in r.stdout + r.stderr
    with pytest.raises(PackError, match="sha256 does not match"):
        Engine().load_agent(bad)


def test_a_pack_of_the_other_kind_is_refused(packs, tiny_fit, tiny_zoo, tmp_path):
    path, _ = packs[A4]
    _, problems = check_agent_pack(tmp_path)  # an empty folder
    assert problems and "manifest.json: missing" in problems[0]
    from stamp_deploy.export.exporter import export_pack

    export_pack(tiny_fit, tmp_path / "pair", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    with pytest.raises(PackError, match="kind"):
        Engine().load_agent(tmp_path / "pair")
    with pytest.raises(PackError):
        Engine().load(path)  # an agent pack is not a group pack


def test_engine_refuses_features_that_do_not_fit(packs):
    path, model = packs[A4]
    engine = Engine()
    with pytest.raises(EngineError, match="no agent pack loaded"):
        engine.fuse_decode(np.zeros((1, *model.feature_spec.shape), np.float32))
    engine.load_agent(path)
    c, h, w = model.feature_spec.shape
    cases = {
        "must have shape": np.zeros((2, c + 1, h, w), np.float32),
        "must be a float32 array": np.zeros((2, c, h, w), np.float64),
        "NaN or infinite": np.full((2, c, h, w), np.nan, np.float32),
        "the graph takes 1 to": np.zeros((0, c, h, w), np.float32),
    }
    for message, x in cases.items():
        with pytest.raises(EngineError, match=message):
            engine.fuse_decode(x)
