"""The heterogeneous evaluation and collaboration groups on a tiny zoo."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stamp_deploy.cfa.fit import FitRecipe, parse_weights
from stamp_deploy.cfa.groups import GroupRule, admit, load_groups
from stamp_deploy.cfa.job import fit_adapter, load_pair
from stamp_deploy.evaluate.hetero import SETTINGS, Group, HeteroSetting, assemble, assign_types, evaluate_hetero
from stamp_deploy.world.dataset import SceneShards, dataset_dir
from stamp_deploy.world.simulate import WorldConfig
from stamp_deploy.zoo.registry import load_model
from stamp_deploy.zoo.resolve import resolve_agent

USER = "tests.test_agent_models:make_user_model"
A4 = "agent4-lidar-pillars-pyramid-dynamic"


@pytest.fixture(scope="module")
def fitted(tiny_zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("fits")
    recipe = FitRecipe(epochs=1, hidden=16, blocks=1)
    for name in (USER, A4):
        fit_adapter(
            name,
            "protocol",
            out / name.replace(":", "."),
            recipe,
            train_samples=4,
            val_samples=2,
            root=tiny_zoo["root"],
            cache_root=tiny_zoo["base"] / "cache",
            zoo=tiny_zoo["zoo"],
        )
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
    with torch.no_grad():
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


def test_egos_are_scored_while_every_agent_runs_on_the_cavs(fitted):
    setting = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    full = evaluate_hetero(setting, fitted["scenes"], sigmas=(0.0,))
    only = evaluate_hetero(setting, fitted["scenes"], sigmas=(0.0,), egos=[A4])
    for row, per_agent in only["sigma=0.0"].items():
        assert per_agent == {A4: full["sigma=0.0"][row][A4]}  # the same neighbours as in the full table
    with pytest.raises(ValueError, match="ego 'nobody' is not an agent of the evaluation"):
        evaluate_hetero(setting, fitted["scenes"], sigmas=(0.0,), egos=["nobody"])
    alone = HeteroSetting({A4: fitted["agents"][A4]}, {"all": {A4: fitted["pairs"][A4]}})
    with pytest.raises(ValueError, match="needs at least two agents"):
        evaluate_hetero(alone, fitted["scenes"], sigmas=(0.0,))


def test_variants_are_extra_stamp_rows_of_the_same_pass(fitted):
    setting = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    same = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    res = evaluate_hetero(
        setting, fitted["scenes"], sigmas=(0.0,), settings=("non-collab", "STAMP"), variants={"again": same}
    )
    block = res["sigma=0.0"]
    assert list(block) == ["non-collab", "STAMP", "STAMP (again)"]
    assert block["STAMP (again)"] == block["STAMP"]
    with pytest.raises(ValueError, match="variant 'x' has agents"):
        evaluate_hetero(
            setting,
            fitted["scenes"],
            sigmas=(0.0,),
            variants={"x": HeteroSetting({A4: fitted["agents"][A4]}, {"all": {A4: fitted["pairs"][A4]}})},
        )


def _engines(fitted, tiny_zoo, tmp_path) -> dict:
    """One engine per vehicle type, each holding the pack exported from its pair in group ``all``."""
    from stamp_deploy.export.exporter import export_pack
    from stamp_deploy.runtime.engine import Engine

    engines = {}
    for name in fitted["agents"]:
        fit_dir = fitted["out"] / (USER.replace(":", ".") if name == "user" else name)
        export_pack(
            fit_dir, tmp_path / name, group="all", name=f"all--{name}", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"]
        )
        # the evaluation replays unsigned messages stamped 0.0; its STAMP rows measure collaboration without the
        # guard (each pack here is exported alone, its guard knowing no other member's traffic)
        engines[name] = Engine(accept_unsigned=True, freshness_s=None, guard=False)
        engines[name].load(tmp_path / name)
    return engines


def test_stamp_through_the_runtime_equals_torch(fitted, tiny_zoo, tmp_path):
    """Packs exported from the same pairs, one engine per vehicle type, real wire messages, and
    the zoo agent's own fusion + decoder from its agent pack: the STAMP row through onnxruntime
    equals the torch row on every metric."""
    from stamp_deploy.export.agent_pack import export_agent_pack

    engines = _engines(fitted, tiny_zoo, tmp_path)
    export_agent_pack(A4, tmp_path / "agent-A4", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    engines[A4].load_agent(tmp_path / "agent-A4")  # the user's model keeps its own fusion in torch
    torch_setting = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]})
    runtime = HeteroSetting(fitted["agents"], {"all": fitted["pairs"]}, engines=engines)
    res = evaluate_hetero(
        torch_setting, fitted["scenes"], sigmas=(0.0, 0.4), settings=("STAMP",), variants={"onnxruntime": runtime}
    )
    for sigma, block in res.items():
        for agent, metrics in block["STAMP"].items():
            for k, v in metrics.items():
                w = block["STAMP (onnxruntime)"][agent][k]
                assert (v != v and w != w) or abs(v - w) <= 0.005, (sigma, agent, k, v, w)
    # the tiny models score ~0, so compare what the ego decodes from: the fused features of both paths
    from stamp_deploy.evaluate.hetero import assemble_runtime, fuse_decode_runtime
    from stamp_deploy.geometry.pose import PoseNoise
    from stamp_deploy.models.agent import FeatureBatch
    from stamp_deploy.models.runner import noisy_poses
    from stamp_deploy.world.loader import collate_scenes

    scene = fitted["scenes"][0]
    batch = collate_scenes([scene])
    with torch.no_grad():
        feats = {n: m.encode(batch) for n, m in fitted["agents"].items()}
    poses = noisy_poses(batch, PoseNoise(0.4, seed=0))
    names = list(fitted["agents"])
    for ego in names:
        model = fitted["agents"][ego]
        types = assign_types(names, ego, scene.num_agents, 0)
        with torch.no_grad():
            x, keep = assemble(torch_setting, feats, ego, types, "STAMP")
            ref = model.fuse(x, FeatureBatch.of_agents(batch, keep), poses[keep])
            xr, keep_r, p = assemble_runtime(runtime, feats, ego, types, poses)
            got = model.fuse(xr, FeatureBatch.of_agents(batch, keep_r), p)
            decoded_ref = model.decode(ref)
            decoded = fuse_decode_runtime(model, engines[ego], xr, FeatureBatch.of_agents(batch, keep_r), p)
        assert keep_r == keep and len(keep) > 1
        assert (got - ref).abs().max() <= 1e-3 * max(1.0, float(ref.abs().max())), ego
        for k, v in decoded_ref.items():
            assert (decoded[k] - v).abs().max() <= 1e-3 * max(1.0, float(v.abs().max())), (ego, k)


def test_without_a_common_group_stamp_is_the_ego_alone(fitted):
    apart = HeteroSetting(
        fitted["agents"],
        {"g1": {"user": fitted["pairs"]["user"]}, "g2": {A4: fitted["pairs"][A4]}},
        [Group("g1", "protocol", ("user",)), Group("g2", "protocol", (A4,))],
    )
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
    f.write_text(
        json.dumps({"groups": [{"name": "g", "protocol": "protocol", "candidates": {A4: str(fitted["out"] / A4)}}]})
    )
    gf = load_groups(f)
    assert gf.rules[0].name == "g" and gf.candidates["g"][A4].exists()
    f.write_text("{}")
    with pytest.raises(ValueError, match="at least one group"):
        load_groups(f)


def test_groups_file_forms_and_default_fit_folders(tmp_path):
    from stamp_deploy.cfa.job import default_fit_dir

    f = tmp_path / "g.json"
    f.write_text(
        json.dumps(
            {
                "groups": [
                    {"name": "core", "protocol": "protocol", "candidates": [A4, USER]},
                    {"name": "c16", "protocol": "protocol-c16", "candidates": {A4: "fits/a4"}},
                ]
            }
        )
    )
    gf = load_groups(f)
    assert gf.candidates["core"] == {
        A4: Path("exports/fits/protocol") / A4,
        USER: Path("exports/fits/protocol/tests.test_agent_models.make_user_model"),
    }
    assert gf.candidates["c16"] == {A4: tmp_path / "fits/a4"}
    assert default_fit_dir(A4, "protocol", FitRecipe(loss="feature")) == Path("exports/fits/protocol-feature") / A4
    assert (
        default_fit_dir(A4, "protocol-c16", FitRecipe(kind="conv1x1")) == Path("exports/fits/protocol-c16-conv1x1") / A4
    )
    assert default_fit_dir(A4, "protocol", FitRecipe(epochs=1, lr=0.1)) == Path("exports/fits/protocol") / A4
    assert (
        default_fit_dir(A4, "protocol", FitRecipe(hidden=32, blocks=1, revert_context="ego"))
        == Path("exports/fits/protocol-h32-b1-ego") / A4
    )
    reverter_by_decision = FitRecipe(
        revert_context="ego", weights=parse_weights(["feature_revert=0", "feature_cycle=0"])
    )
    assert default_fit_dir(A4, "protocol", reverter_by_decision) == Path("exports/fits/protocol-ego-fr0-fc0") / A4
    assert (
        default_fit_dir(A4, "protocol", FitRecipe(weights=parse_weights(["decision_adapt=0.5"])))
        == Path("exports/fits/protocol") / A4
    )
    f.write_text(json.dumps({"groups": [{"name": "x", "protocol": "protocol", "candidates": 3}]}))
    with pytest.raises(ValueError, match=r"groups\[0\]: candidates must map agent -> fit folder, or list agent names"):
        load_groups(f)


def test_group_admit_cli(fitted, tiny_zoo, tmp_path):
    f = tmp_path / "groups.json"
    f.write_text(
        json.dumps(
            {
                "groups": [
                    {"name": "open", "protocol": "protocol", "candidates": {A4: str(fitted["out"] / A4)}},
                    {
                        "name": "strict",
                        "protocol": "protocol",
                        "admission": {"min_protocol_metric": 1.01},
                        "candidates": {A4: str(fitted["out"] / A4)},
                    },
                ]
            }
        )
    )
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


USER_MODULE = '''
"""An agent model that exists only in this test's folder: its own FeatureSpec, library parts."""
import torch
from stamp_deploy.models.agent import AgentModel
from stamp_deploy.models.encoders import PointPillarsEncoder
from stamp_deploy.models.fusion import MaxFusion
from stamp_deploy.models.heads import DetectionHead
from stamp_deploy.spec import FeatureSpec


def make():
    spec = FeatureSpec.square(24, 40, 32.0)
    torch.manual_seed(1)
    return AgentModel("my-lidar-det", "lidar", "detection", spec, PointPillarsEncoder(spec, backbone_channels=(16, 24)),
                      MaxFusion(), DetectionHead(spec))
'''


def test_a_model_defined_in_a_test_is_fitted_and_evaluated_through_the_commands(tiny_zoo, tmp_path):
    (tmp_path / "my_agent.py").write_text(USER_MODULE)
    stamp = str(Path(sys.executable).with_name("stamp"))
    env = {**os.environ, "STAMP_ZOO": str(tiny_zoo["zoo"]), "COLUMNS": "200"}
    common = ["--root", str(tiny_zoo["root"])]
    fits = tmp_path / "fits"
    for ref in ("my_agent:make", A4):
        r = subprocess.run(
            [
                stamp,
                "fit-adapter",
                ref,
                "--protocol",
                "protocol",
                "--out",
                str(fits / ref.replace(":", ".")),
                "--epochs",
                "1",
                "--hidden",
                "16",
                "--blocks",
                "1",
                "--train-samples",
                "4",
                "--val-samples",
                "2",
                "--cache",
                str(tmp_path / "cache"),
                *common,
            ],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        assert r.returncode == 0, r.stdout + r.stderr
    fit = json.loads((fits / "my_agent.make" / "fit.json").read_text())
    assert fit["agent"]["feature_spec"]["channels"] == 24 and fit["agent"]["feature_spec"]["height"] == 40
    assert fit["pair"]["local"]["height"] == 40 and fit["pair"]["protocol"]["height"] == 64
    out = tmp_path / "hetero.json"
    r = subprocess.run(
        [
            stamp,
            "eval",
            "hetero",
            "--fits",
            str(fits),
            "--agent",
            "my_agent:make",
            "--agent",
            A4,
            "--samples",
            "2",
            "--noise",
            "0",
            "--json",
            str(out),
            "--markdown",
            str(tmp_path / "t.md"),
            *common,
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())
    assert res["main_metrics"] == {"my_agent:make": "ap@0.5", A4: "iou/vehicle"}
    block = res["results"]["sigma=0.0"]
    assert set(block) == set(SETTINGS)
    for st in SETTINGS:
        assert 0.0 <= block[st][A4]["iou/vehicle"] <= 1.0
        assert block[st]["my_agent:make"]["num_gt"] == block["non-collab"]["my_agent:make"]["num_gt"]
    assert "my_agent:make (ap@0.5)" in (tmp_path / "t.md").read_text()
    r = subprocess.run(
        [
            stamp,
            "eval",
            "hetero",
            "--fits",
            str(fits),
            "--agent",
            "my_agent:make",
            "--agent",
            A4,
            "--ego",
            A4,
            "--samples",
            "2",
            "--noise",
            "0",
            "--json",
            str(out),
            *common,
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    only = json.loads(out.read_text())
    assert only["main_metrics"] == {A4: "iou/vehicle"} and only["results"]["sigma=0.0"]["STAMP"] == {
        A4: block["STAMP"][A4]
    }
    r = subprocess.run(
        [stamp, "eval", "hetero", "--fits", str(fits), "--agent", A4, "--samples", "2", *common],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert (
        r.returncode == 2
        and "needs at least two agents" in r.stdout + r.stderr
        and "Traceback" not in r.stdout + r.stderr
    )
    r = subprocess.run(
        [
            stamp,
            "eval",
            "hetero",
            "--fits",
            str(fits),
            "--agent",
            "my_agent:make",
            "--agent",
            A4,
            "--ego",
            "nobody",
            *common,
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "--ego 'nobody' is not one of the agents" in r.stdout + r.stderr


def test_a_pair_fitted_for_other_weights_is_refused(fitted, tiny_zoo, tmp_path):
    from stamp_deploy.zoo.registry import load_card

    stale = resolve_agent(USER)
    with torch.no_grad():
        next(stale.parameters()).add_(1.0)  # the agent was retrained since its pair was fitted
    with pytest.raises(ValueError, match="fitted for other weights.*refit with `stamp fit-adapter"):
        load_pair(fitted["out"] / USER.replace(":", "."), stale, load_card("protocol", tiny_zoo["zoo"]))
    pair, _ = load_pair(fitted["out"] / A4, fitted["agents"][A4], load_card("protocol", tiny_zoo["zoo"]))
    assert pair.adapter.dst.channels == 64


def test_a_candidate_without_a_fit_is_refused_with_the_command_that_fits_it(tmp_path):
    """The README's commands run in order: `stamp group admit` before every group's pairs are fitted says who is
    missing and how to fit it, instead of stopping at the first missing fit."""
    from stamp_deploy.cfa.groups import resolve_members

    groups = tmp_path / "groups.json"
    groups.write_text(json.dumps({"groups": [{"name": "g", "protocol": "protocol", "candidates": {A4: "fits/a4"}}]}))
    _, decisions = resolve_members(groups)
    ok, reasons, fit_dir = decisions["g"][A4]
    assert not ok and fit_dir == tmp_path / "fits" / "a4"
    assert f"stamp fit-adapter {A4} --protocol protocol --out {fit_dir}" in reasons[0]


def test_time_and_pose_through_the_runtime_equal_torch(fitted, tiny_zoo, tmp_path):
    """The rows that bring messages forward (on a sequence, 300 ms late) and that correct poses (σ = 0.4) give the
    same metrics through the engines as in torch: both run the same numpy code on the same protocol maps."""
    from stamp_deploy.evaluate.latency import captures, evaluate_latency, message_ages
    from stamp_deploy.world.dataset import sample_seed
    from stamp_deploy.world.sequence import simulate_sequence

    engines = _engines(fitted, tiny_zoo, tmp_path)
    pairs = {"all": fitted["pairs"]}

    def rows(**flags):  # the same row in torch and through the engines
        return HeteroSetting(fitted["agents"], pairs, **flags), HeteroSetting(
            fitted["agents"], pairs, engines=engines, **flags
        )

    torch_c, runtime_c = rows(correct=True)
    res = evaluate_hetero(
        HeteroSetting(fitted["agents"], pairs),
        fitted["scenes"],
        sigmas=(0.4,),
        settings=(),
        variants={"corrected": torch_c, "onnxruntime, corrected": runtime_c},
    )
    _same_rows(res, "STAMP (corrected)", "STAMP (onnxruntime, corrected)")

    seq = simulate_sequence(sample_seed(0, "test", 0))
    picks, before = captures(seq, 0.3)
    assert picks[0] == seq.num_frames - 1 and all(p - b == 2 for p, b in zip(picks[1:], before[1:]))
    assert all(0.3 <= a < 0.4 + 1e-9 for a in message_ages(seq, 0.3))
    torch_m, runtime_m = rows(compensate=True)
    res = evaluate_latency(
        HeteroSetting(fitted["agents"], pairs),
        [seq],
        (300,),
        settings=("non-collab", "STAMP"),
        variants={"moved": torch_m, "onnxruntime, moved": runtime_m},
    )
    assert set(res) == {"latency=300", "age_ms"} and 300 <= res["age_ms"]["300"] < 400
    _same_rows(res, "STAMP (moved)", "STAMP (onnxruntime, moved)")
    with pytest.raises(ValueError, match="too few"):
        captures(seq, 0.6)


def _same_rows(res: dict, a: str, b: str) -> None:
    for key, block in res.items():
        if key == "age_ms":
            continue
        for agent, metrics in block[a].items():
            for k, v in metrics.items():
                w = block[b][agent][k]
                assert (v != v and w != w) or abs(v - w) <= 0.005, (key, agent, k, v, w)
