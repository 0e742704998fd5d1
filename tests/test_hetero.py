"""The heterogeneous evaluation and collaboration groups on a tiny zoo."""

import json
import subprocess
import os
import sys
from pathlib import Path

import pytest
import torch

from stamp_deploy.cfa.fit import FitRecipe
from stamp_deploy.cfa.groups import GroupRule, admit, load_groups
from stamp_deploy.cfa.job import fit_adapter, load_pair
from stamp_deploy.evaluate.hetero import SETTINGS, Group, HeteroSetting, assemble, assign_types, evaluate_hetero
from stamp_deploy.models.resolve import resolve_agent
from stamp_deploy.world.dataset import SceneShards, dataset_dir
from stamp_deploy.world.simulate import WorldConfig
from stamp_deploy.zoo.registry import load_model

USER = "tests.test_agent_models:make_user_model"
A4 = "agent4-lidar-pillars-pyramid-dynamic"


@pytest.fixture(scope="module")
def fitted(tiny_zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("fits")
    recipe = FitRecipe(epochs=1, hidden=16, blocks=1)
    for name in (USER, A4):
        fit_adapter(name, "protocol", out / name.replace(":", "."), recipe, train_samples=4, val_samples=2,
                    root=tiny_zoo["root"], cache_root=tiny_zoo["base"] / "cache", zoo=tiny_zoo["zoo"])
    agents = {"user": resolve_agent(USER), A4: load_model(A4, tiny_zoo["zoo"])}
    pairs = {"user": load_pair(out / USER.replace(":", "."))[0], A4: load_pair(out / A4)[0]}
    scenes = SceneShards(dataset_dir(tiny_zoo["root"], WorldConfig(), 0), "test")[:2]
    return {"out": out, "agents": agents, "pairs": pairs, "scenes": scenes}


def test_types_rotate_with_the_scene():
    names = ["a", "b", "c", "d"]
    assert assign_types(names, "b", 4, 0) == ["b", "a", "c", "d"]
    assert assign_types(names, "b", 3, 1) == ["b", "c", "d"]
    assert assign_types(names, "a", 5, 0) == ["a", "b", "c", "d", "b"]


def test_table_structure_and_what_each_setting_feeds(fitted):
    setting = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    res = evaluate_hetero(setting, fitted["scenes"], sigmas=(0.0, 0.4))
    assert list(res) == ["sigma=0.0", "sigma=0.4"]
    for block in res.values():
        assert list(block) == list(SETTINGS)
        assert set(block["STAMP"]) == {"user", A4}
    assert res["sigma=0.0"]["non-collab"] == res["sigma=0.4"]["non-collab"]

    from stamp_deploy.world.loader import collate_scenes

    scene = fitted["scenes"][0]
    batch = collate_scenes([scene])
    feats = {n: m.encode(batch) for n, m in fitted["agents"].items()}
    types = assign_types(list(feats), A4, scene.num_agents, 0)
    solo, keep = assemble(setting, feats, A4, types, "non-collab")
    assert keep == [0] and torch.equal(solo, feats[A4][:1])
    raw, keep = assemble(setting, feats, A4, types, "collab w/o CFA")
    stamp, keep2 = assemble(setting, feats, A4, types, "STAMP")
    assert keep == keep2 == list(range(scene.num_agents))
    spec = fitted["agents"][A4].feature_spec
    assert raw.shape == stamp.shape == (scene.num_agents, *spec.shape)
    assert torch.equal(raw[0], stamp[0])  # the ego's own feature is never translated
    expected = fitted["pairs"][A4].reverter(fitted["pairs"]["user"].adapter(feats["user"][1:2]))
    torch.testing.assert_close(stamp[1:2], expected)


def test_without_a_common_group_stamp_is_the_ego_alone(fitted):
    apart = HeteroSetting(fitted["agents"], {"g1": {"user": fitted["pairs"]["user"]}, "g2": {A4: fitted["pairs"][A4]}},
                          [Group("g1", "protocol", ("user",)), Group("g2", "protocol", (A4,))])
    res = evaluate_hetero(apart, fitted["scenes"], sigmas=(0.0,))
    assert res["sigma=0.0"]["STAMP"] == res["sigma=0.0"]["non-collab"]
    with pytest.raises(ValueError, match="no adapter/reverter pair for member"):
        HeteroSetting(fitted["agents"], {"g1": {}}, [Group("g1", "protocol", ("user",))])


def test_admission_decides_from_fit_json_and_says_why(fitted, tmp_path):
    fit = json.loads((fitted["out"] / A4 / "fit.json").read_text())
    value = next(iter(fit["validation"]["protocol_metric_on_adapted"].values()))
    ident = {"id": fit["protocol"]["id"], "version": fit["protocol"]["version"]}
    ok, why = admit(GroupRule("g", "protocol", {"min_protocol_metric": value - 0.01}), fit, ident)
    assert ok and any("pass" in w for w in why)
    ok, why = admit(GroupRule("g", "protocol", {"min_protocol_metric": value + 0.01}), fit, ident)
    assert not ok and any("FAIL" in w for w in why)
    ok, why = admit(GroupRule("g", "protocol"), fit, {"id": "other", "version": "9"})
    assert not ok and "fitted against protocol" in why[0]
    with pytest.raises(ValueError, match="unknown admission criteria"):
        GroupRule("g", "protocol", {"min_vibes": 1})
    f = tmp_path / "groups.json"
    f.write_text(json.dumps({"groups": [{"name": "g", "protocol": "protocol", "candidates": {A4: str(fitted["out"] / A4)}}]}))
    gf = load_groups(f)
    assert gf.rules[0].name == "g" and gf.candidates["g"][A4].exists()
    f.write_text("{}")
    with pytest.raises(ValueError, match="at least one group"):
        load_groups(f)


def test_group_admit_cli(fitted, tiny_zoo, tmp_path):
    f = tmp_path / "groups.json"
    f.write_text(json.dumps({"groups": [
        {"name": "open", "protocol": "protocol", "candidates": {A4: str(fitted["out"] / A4)}},
        {"name": "strict", "protocol": "protocol", "admission": {"min_protocol_metric": 1.01},
         "candidates": {A4: str(fitted["out"] / A4)}},
    ]}))
    stamp = str(Path(sys.executable).with_name("stamp"))
    env = {**os.environ, "STAMP_ZOO": str(tiny_zoo["zoo"]), "COLUMNS": "200"}
    r = subprocess.run([stamp, "group", "admit", str(f), "--json"], capture_output=True, text=True, env=env)
    assert r.returncode == 1, r.stderr  # one refusal
    out = json.loads(r.stdout)
    assert out["open"][A4]["admitted"] is True and out["strict"][A4]["admitted"] is False
    assert any("FAIL" in line for line in out["strict"][A4]["reasons"])


def test_alignment_figure(fitted, tmp_path):
    from stamp_deploy.evaluate.figures import alignment_figure
    from stamp_deploy.world.preview import save_figure

    setting = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    path = save_figure(alignment_figure(setting, fitted["scenes"][0]), tmp_path / "align.png")
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 20_000
