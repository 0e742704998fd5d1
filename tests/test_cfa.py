"""Collaborative feature alignment end to end on a tiny zoo, with real files and caches."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stamp_deploy.cfa.cache import FeatureCache, model_digest
from stamp_deploy.cfa.fit import FitRecipe, parse_weights
from stamp_deploy.cfa.job import fit_adapter, load_pair
from stamp_deploy.spec import FeatureSpecError
from stamp_deploy.world.dataset import dataset_dir
from stamp_deploy.world.simulate import WorldConfig
from stamp_deploy.zoo.registry import ZooError, load_model

USER = "tests.test_agent_models:make_user_model"


def _fit(tiny_zoo, agent, out, **kw):
    recipe = FitRecipe(**{"epochs": 2, "batch_size": 2, "hidden": 16, "blocks": 1, **kw})
    return fit_adapter(
        agent,
        "protocol",
        out,
        recipe,
        train_samples=4,
        val_samples=2,
        root=tiny_zoo["root"],
        cache_root=tiny_zoo["base"] / "cache",
        zoo=tiny_zoo["zoo"],
    )


def test_user_model_gets_a_pair_and_only_the_pair_learns(tiny_zoo, tmp_path):
    protocol = load_model("protocol", tiny_zoo["zoo"])
    before = model_digest(protocol)
    fit = _fit(tiny_zoo, USER, tmp_path / "fit")
    assert (tmp_path / "fit" / "pair.safetensors").exists()
    on_disk = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert on_disk == json.loads(json.dumps(fit))
    assert [e["epoch"] for e in fit["epochs"]] == [1, 2]
    assert fit["epochs"][0]["lr"] == 0.01 and fit["epochs"][1]["lr"] == pytest.approx(0.001)
    for k in ("feature_adapt", "feature_revert", "feature_cycle", "decision_adapt", "decision_revert"):
        assert k in fit["epochs"][0]
    v = fit["validation"]
    assert v["feature_mse_adapt"] >= 0 and v["feature_mse_revert"] >= 0
    assert "ap@0.5" in v["protocol_metric_on_adapted"] and "iou/vehicle" in v["local_metric_on_reverted"]
    assert fit["protocol"]["id"] == "stamp-sim" and fit["agent"]["feature_spec"]["channels"] == 16
    assert model_digest(load_model("protocol", tiny_zoo["zoo"])) == before  # frozen parts untouched on disk
    pair, fit2 = load_pair(tmp_path / "fit")
    assert pair.adapter.src.channels == 16 and pair.adapter.dst.channels == 64

    # second fit on the same data reuses every feature cache
    again = _fit(tiny_zoo, USER, tmp_path / "fit-b")
    assert all(c["reused"] for c in again["feature_cache"].values())
    assert sum(again["wall_s"]["feature_cache_build"].values()) == 0
    # what the cache saves: one measured pass of each frozen encoder per epoch
    # (the reused caches report the pass time their manifests recorded, rounded to 10 ms)
    assert again["wall_s"]["encoders_without_cache"] == pytest.approx(fit["wall_s"]["encoders_without_cache"], abs=0.05)
    assert (
        fit["wall_s"]["encoders_without_cache"]
        >= 2 * sum(fit["wall_s"]["feature_cache_build"][k] for k in ("local_train", "protocol_train")) - 0.02
    )
    # same seed, same recipe, same caches: same result
    assert again["epochs"] == fit["epochs"]


def test_gradients_reach_only_what_each_term_trains(tiny_zoo):
    from stamp_deploy.cfa.fit import _batch, _terms
    from stamp_deploy.cfa.translator import AdapterReverterPair
    from stamp_deploy.world.dataset import SceneShards
    from stamp_deploy.world.loader import collate_scenes
    from stamp_deploy.zoo.resolve import resolve_agent

    agent = resolve_agent(USER)
    protocol = load_model("protocol", tiny_zoo["zoo"])
    for m in (agent, protocol):
        m.eval()
        m.requires_grad_(False)
    scenes = SceneShards(dataset_dir(tiny_zoo["root"], WorldConfig(), 0), "train")[:2]
    batch = _batch(scenes, [0, 1])
    cb = collate_scenes(scenes)
    f_local, f_proto = agent.encode(cb), protocol.encode(cb)
    pair = AdapterReverterPair(agent.feature_spec, protocol.feature_spec, hidden=16, blocks=1)
    terms = _terms(pair, agent, protocol, f_local, f_proto, batch, "both")
    expect = {
        "feature_adapt": ("adapter",),
        "feature_revert": ("reverter",),
        "feature_cycle": ("reverter",),
        "decision_adapt": ("adapter",),
        "decision_revert": ("reverter",),
    }
    for name, parts in expect.items():
        pair.zero_grad(set_to_none=True)
        terms[name].backward(retain_graph=True)
        for part in ("adapter", "reverter"):
            grads = [p.grad for p in getattr(pair, part).parameters()]
            reached = any(g is not None and g.abs().sum() > 0 for g in grads)
            assert reached == (part in parts), f"{name} -> {part}"
    assert all(p.grad is None for p in protocol.parameters()) and all(p.grad is None for p in agent.parameters())

    # as deployed: the ego keeps its own feature, only the neighbours' are reverted
    from stamp_deploy.cfa.fit import _with_own_ego

    mixed = _with_own_ego(pair.reverter(f_proto), f_local, batch)
    egos = [0, int(batch.record_len[0])]
    assert torch.equal(mixed[egos], f_local[egos])
    others = [i for i in range(len(f_local)) if i not in egos]
    assert not torch.equal(mixed[others], f_local[others])
    ego_terms = _terms(pair, agent, protocol, f_local, f_proto, batch, "decision", "ego")
    assert set(ego_terms) == {"decision_adapt", "decision_revert"}
    pair.zero_grad(set_to_none=True)
    ego_terms["decision_revert"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pair.reverter.parameters())
    assert all(p.grad is None for p in pair.adapter.parameters())
    with pytest.raises(ValueError, match="--revert-context must be one of protocol, ego"):
        FitRecipe(revert_context="sideways")


def test_loss_weights_from_the_command_line(tmp_path):
    w = parse_weights(["feature_revert=0", "decision_revert = 1.5"])
    assert (w.feature_revert, w.feature_cycle, w.decision_revert) == (0.0, 0.5, 1.5)
    with pytest.raises(ValueError, match="NAME one of feature_adapt, feature_revert"):
        parse_weights(["feature=1"])
    with pytest.raises(ValueError, match="'x' is not a number"):
        parse_weights(["feature_cycle=x"])
    with pytest.raises(ValueError, match="finite number >= 0"):
        parse_weights(["feature_cycle=-1"])
    r = subprocess.run(
        [
            str(Path(sys.executable).with_name("stamp")),
            "fit-adapter",
            USER,
            "--weight",
            "feature=1",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "--weight 'feature=1'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


def test_fit_resumes_after_an_interruption(tiny_zoo, tmp_path):
    straight = _fit(tiny_zoo, USER, tmp_path / "a", epochs=3)
    # interrupt: run one epoch, then the 3-epoch recipe continues from its checkpoint
    from stamp_deploy.cfa import fit as fit_mod

    calls = {"n": 0}
    original = fit_mod.validate_pair

    def die(*a, **k):
        calls["n"] += 1
        raise KeyboardInterrupt

    fit_mod.validate_pair = die
    try:
        with pytest.raises(KeyboardInterrupt):
            _fit(tiny_zoo, USER, tmp_path / "b", epochs=3)
    finally:
        fit_mod.validate_pair = original
    assert (tmp_path / "b" / ".checkpoint" / "state.json").exists() and not (tmp_path / "b" / "fit.json").exists()
    resumed = _fit(tiny_zoo, USER, tmp_path / "b", epochs=3)
    assert resumed["epochs"] == straight["epochs"]
    assert not (tmp_path / "b" / ".checkpoint").exists()


def test_bad_input_is_refused_before_training(tiny_zoo, tmp_path):
    with pytest.raises(ZooError, match="no zoo entry named 'nope'"):
        fit_adapter(USER, "nope", tmp_path / "x", zoo=tiny_zoo["zoo"])
    with pytest.raises(ZooError, match="not a protocol"):
        fit_adapter(USER, "agent4-lidar-pillars-pyramid-dynamic", tmp_path / "x", zoo=tiny_zoo["zoo"])
    with pytest.raises(ValueError, match="does not implement the agent-model interface"):
        fit_adapter("tests.test_agent_models:not_a_model", "protocol", tmp_path / "x", zoo=tiny_zoo["zoo"])
    with pytest.raises(FeatureSpecError, match="do not overlap"):
        fit_adapter("tests.test_cfa:far_away_model", "protocol", tmp_path / "x", zoo=tiny_zoo["zoo"])
    with pytest.raises(ValueError, match="--loss must be one of"):
        FitRecipe(loss="everything")
    assert not (tmp_path / "x").exists()


def far_away_model():
    from stamp_deploy.models.agent import AgentModel
    from stamp_deploy.models.encoders import PointPillarsEncoder
    from stamp_deploy.models.fusion import MaxFusion
    from stamp_deploy.models.heads import DynamicSegmentationHead
    from stamp_deploy.spec import FeatureSpec

    spec = FeatureSpec(16, 32, 32, 100.0, 100.0, 164.0, 164.0)
    return AgentModel(
        "far",
        "lidar",
        "dynamic_seg",
        spec,
        PointPillarsEncoder(spec, backbone_channels=(16, 16)),
        MaxFusion(),
        DynamicSegmentationHead(spec),
    )


def test_stale_feature_cache_is_detected(tiny_zoo, tmp_path):
    from stamp_deploy.world.dataset import SceneShards
    from stamp_deploy.zoo.resolve import resolve_agent

    scenes = SceneShards(dataset_dir(tiny_zoo["root"], WorldConfig(), 0), "val")[:2]
    model = resolve_agent(USER)
    cache = FeatureCache(tmp_path, model, "user", {"w": 1}, "val", 2).build(scenes)
    assert FeatureCache(tmp_path, model, "user", {"w": 1}, "val", 2).is_complete()
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    changed = FeatureCache(tmp_path, model, "user", {"w": 1}, "val", 2)
    assert changed.digest != cache.digest and not changed.is_complete()
    assert changed.build(scenes).reused is False
    assert FeatureCache(tmp_path, model, "user", {"w": 2}, "val", 2).is_complete() is False


def test_fit_from_an_opv2v_folder_written_by_the_simulator(tiny_zoo, tmp_path):
    import os
    from pathlib import Path

    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from stamp_cli.main import app
    from stamp_deploy.cfa.job import fit_status, load_protocol
    from stamp_deploy.cfa.paired_data import data_identity
    from stamp_deploy.world.dataset import SceneShards
    from stamp_deploy.world.loader import collate_scenes
    from stamp_deploy.world.opv2v import OPV2VDataset, OPV2VFormatError
    from stamp_deploy.zoo.resolve import resolve_agent

    opv = tmp_path / "opv2v"
    for split, n in (("train", 4), ("val", 2)):
        r = CliRunner().invoke(
            app,
            [
                "world",
                "to-opv2v",
                "--root",
                str(tiny_zoo["root"]),
                "--split",
                split,
                "--limit",
                str(n),
                "--out",
                str(opv),
            ],
        )
        assert r.exit_code == 0, r.output
    recipe = FitRecipe(epochs=1, hidden=16, blocks=1)
    kw = dict(cache_root=tmp_path / "cache", zoo=tiny_zoo["zoo"], opv2v=opv)
    fit = fit_adapter(USER, "protocol", tmp_path / "fit", recipe, train_samples=100, val_samples=2, **kw)
    d = fit["data"]
    assert (d["source"], d["train_split"], d["val_split"], d["train_samples"], d["val_samples"]) == (
        "opv2v",
        "train",
        "val",
        4,
        2,
    )
    assert fit["validation"]["scenes"] == 2 and (tmp_path / "fit" / "pair.safetensors").exists()

    # the OPV2V frames are the simulator's scenes: the cached features are theirs, bit for bit
    # (the reader lists a frame's agents by id, so its ego is the lowest id, as OpenCOOD's is)
    model = resolve_agent(USER).eval()
    sim = {s.scene_id: s for s in SceneShards(dataset_dir(tiny_zoo["root"], WorldConfig(), 0), "train")[:4]}
    cached = load_file(str(Path(fit["feature_cache"]["local_train"]["dir"]) / "shard-00000.safetensors"))
    frames = OPV2VDataset(opv, "train", load_images=False)
    with torch.no_grad():
        for i in range(4):
            scene = sim[frames[i].scene_id]
            row = {a.agent_id: k for k, a in enumerate(scene.agents)}
            want = model.encode(collate_scenes([scene])).to(torch.float16)[[row[a.agent_id] for a in frames[i].agents]]
            assert torch.equal(cached[str(i)], want)

    # an edited frame makes the fit and its training caches stale: detected, refitted, not silently reused
    card, _ = load_protocol("protocol", tiny_zoo["zoo"])
    assert fit_status(tmp_path / "fit", model, card, recipe, data_identity(opv, 0, 100, 2)) is None
    edited = min((opv / "train").glob("*/*/*.yaml"))
    st = edited.stat()
    os.utime(edited, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert (
        fit_status(tmp_path / "fit", model, card, recipe, data_identity(opv, 0, 100, 2))
        == "fitted on other data: refitting"
    )
    notes = []
    again = fit_adapter(
        USER, "protocol", tmp_path / "fit", recipe, train_samples=100, val_samples=2, notice=notes.append, **kw
    )
    assert not again["feature_cache"]["local_train"]["reused"] and again["feature_cache"]["local_val"]["reused"]
    assert any("made from other data" in n for n in notes), notes

    (tmp_path / "only-train" / "train").mkdir(parents=True)
    with pytest.raises(OPV2VFormatError, match="fitting reads the OPV2V splits train/ and validate/"):
        fit_adapter(USER, "protocol", tmp_path / "x", recipe, **{**kw, "opv2v": tmp_path / "only-train"})
