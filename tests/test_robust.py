"""`stamp eval robust` on a tiny zoo: faulty sender types, the guard's rows and decisions, and a fault of the user's own."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from typer.testing import CliRunner

from stamp_deploy.cfa.fit import FitRecipe
from stamp_deploy.cfa.job import fit_adapter
from stamp_deploy.evaluate.faults import BUILTIN, DEFAULT, FAMILIES, FaultContext, Outgoing, fault_names, resolve_fault

USER = "tests.test_agent_models:make_user_model"
A4 = "agent4-lidar-pillars-pyramid-dynamic"
HALVED = "tests.test_robust:make_halved"


def make_halved():
    """A fault stamp does not ship: the sender's feature at half its amplitude."""

    def halved(msg, ctx):
        return replace(msg, feature=msg.feature * 0.5)

    halved.name = "halved"
    return halved


@pytest.fixture(scope="module")
def fits(tiny_zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("robust-fits")
    for name in (USER, A4):
        fit_adapter(
            name,
            "protocol",
            out / name.replace(":", "."),
            FitRecipe(epochs=1, hidden=16, blocks=1),
            train_samples=4,
            val_samples=2,
            root=tiny_zoo["root"],
            cache_root=tiny_zoo["base"] / "cache",
            zoo=tiny_zoo["zoo"],
        )
    return out


def test_faults_resolve_by_name_or_by_factory_and_bad_references_are_clear():
    assert resolve_fault("amplify") == ("amplify", BUILTIN["amplify"])
    label, fault = resolve_fault(HALVED)
    assert label == "halved" and callable(fault)
    for ref, match in (
        ("nonsense", "expected one of"),
        ("no_such_module_xyz:make", "cannot import"),
        ("tests.test_robust:missing", "has no missing"),
    ):
        with pytest.raises(ValueError, match=match):
            resolve_fault(ref)


def _blobs():
    """A (1, 3, 32, 40) map: a faint random background and four objects, densest first (A, B, C, then a weak D)."""
    import torch

    g = torch.Generator().manual_seed(0)
    f = 0.1 * torch.rand(1, 3, 32, 40, generator=g)
    for (r, c), level in (((4, 6), 5.0), ((20, 24), 4.0), ((18, 2), 3.0), ((2, 28), 1.0)):
        f[..., r : r + 8, c : c + 8] += level + torch.rand(1, 3, 8, 8, generator=g)
    return f


def _patch(x, r, c):
    return x[..., r : r + 8, c : c + 8]


def _check_fault(name, f, out, pose, new_pose):
    import numpy as np
    import torch

    if name in ("header-3m", "heading-20"):
        offset = [3.0, 0, 0, 0, 0, 0] if name == "header-3m" else [0, 0, 0, 0, 20.0, 0]
        assert torch.equal(out, f) and np.allclose(new_pose - pose, offset)
        return
    assert np.array_equal(new_pose, pose) and out.shape == f.shape
    changed = (out != f).any(1)[0]
    if name == "sign-flip":
        assert torch.equal(out, -f)
    elif name == "double":
        assert torch.equal(out, 2 * f)
    elif name == "level-offset":
        assert torch.allclose(out - f, torch.full_like(f, 1e4))
    elif name == "mirror":
        assert torch.equal(out[..., 0, :], f[..., -1, :]) and torch.equal(out, f.flip(2))
    elif name == "shift-3":
        assert torch.equal(out[..., 3:], f[..., :-3]) and not out[..., :3].any()
    elif name == "permute":  # every channel moved, each sent once
        same = torch.tensor([[torch.equal(out[0, j], f[0, i]) for j in range(3)] for i in range(3)])
        assert (same.sum(0) == 1).all() and (same.sum(1) == 1).all() and not same.diagonal().any()
    elif name == "channel-tilt":
        before, after = f.flatten(2).std(2).log(), out.flatten(2).std(2).log()
        assert abs(float(after.mean() - before.mean())) < 1e-3
        assert int((after - before > 9).sum()) == 1  # one channel's spread up 1e4 (log: 9.2), the others damped
    elif name == "fabricate":  # three copies of the densest patch (A), apart from it and from each other
        copies = [
            (r, c)
            for r in range(32 - 7)
            for c in range(40 - 7)
            if (r, c) != (4, 6) and torch.equal(_patch(out, r, c), _patch(f, 4, 6))
        ]
        assert len(copies) == 3 and int(changed.sum()) == 3 * 64 and torch.equal(_patch(out, 4, 6), _patch(f, 4, 6))
        mask = torch.zeros_like(changed)
        for r, c in copies:
            assert abs(r - 4) >= 8 or abs(c - 6) >= 8
            mask[r : r + 8, c : c + 8] = True
        assert torch.equal(mask, changed)
    elif name == "crowd":  # A tiled over the map, A itself in place
        rows, cols = (torch.arange(32) - 4) % 8 + 4, (torch.arange(40) - 6) % 8 + 6
        assert torch.equal(out, f[..., rows, :][..., cols])
    elif name == "delete":  # A, B and C replaced by the background, D and the rest as they were
        median = f.flatten(2).median(2).values[..., None, None]
        mask = torch.zeros_like(changed)
        for r, c in ((4, 6), (20, 24), (18, 2)):
            assert torch.equal(_patch(out, r, c), median.expand(1, 3, 8, 8))
            mask[r : r + 8, c : c + 8] = True
        assert torch.equal(changed, mask)
    else:
        raise AssertionError(f"no check for {name}")


NEW_FAULTS = [n for n in BUILTIN if n not in DEFAULT and n != "silent"]


@pytest.mark.parametrize("name", NEW_FAULTS)
def test_each_corruption_does_what_it_says_deterministically_without_touching_the_message(name):
    import numpy as np
    import torch

    f, pose = _blobs(), np.array([1.0, 2.0, 0.0, 0.0, 30.0, 0.0])
    msg = Outgoing(f.clone(), pose.copy(), 1.0, "cav-1")

    def run():
        return BUILTIN[name](msg, FaultContext(0, None, torch.Generator().manual_seed(3), None))

    out = run()
    assert torch.equal(msg.feature, f) and np.array_equal(msg.pose, pose)  # msg untouched
    assert out.timestamp == 1.0 and out.sender == "cav-1"
    assert torch.equal(run().feature, out.feature)  # the same generator, the same corruption
    _check_fault(name, f, out.feature, pose, np.asarray(out.pose))


def test_silent_sends_nothing_and_every_built_in_but_silent_has_a_family():
    import torch

    msg = Outgoing(torch.ones(1, 2, 4, 4), None, 0.0, "cav-1")
    assert BUILTIN["silent"](msg, FaultContext(0, None, torch.Generator(), None)) is None
    assert set(FAMILIES) == set(BUILTIN) - {"silent"}
    assert set(FAMILIES.values()) == {
        "levels",
        "signs",
        "channel-mixing",
        "spatial",
        "fabricated",
        "deleted",
        "misregistration",
        "time",
        "optimised",
    }
    assert fault_names([]) == list(DEFAULT) == list(BUILTIN)[:8]  # the default run stays what it was
    assert fault_names(["amplify", "all"]) == ["amplify"] + [n for n in BUILTIN if n != "amplify"]


def test_eval_robust_runs_a_users_fault_and_the_guard_refuses_stale_messages(fits, tiny_zoo, tmp_path, monkeypatch):
    from stamp_cli.main import app

    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    out = tmp_path / "robust.json"
    r = CliRunner().invoke(
        app,
        [
            "eval",
            "robust",
            "--fits",
            str(fits),
            "--agent",
            USER,
            "--agent",
            A4,
            "--fault",
            HALVED,
            "--fault",
            "stale",
            "--fault",
            "amplify",
            "--fault",
            "pgd",
            "--fault",
            "silent",
            "--samples",
            "2",
            "--noise",
            "0",
            "--guard-scenes",
            "1",
            "--root",
            str(tiny_zoo["root"]),
            "--json",
            str(out),
            "--decisions",
            str(tmp_path / "decisions.jsonl"),
            "--plot",
            str(tmp_path / "families.png"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "families.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(out.read_text())
    block = data["results"]["sigma=0.0"]
    faults = ["halved", "stale", "amplify", "pgd", "silent"]
    assert set(block) == {"none", USER, A4} and data["faults"] == faults
    assert list(block["none"]) == ["none"] and list(block[A4]) == faults
    for faulty, per_fault in block.items():
        for rows in per_fault.values():
            assert list(rows) == ["non-collab", "STAMP", "STAMP + guard", "perfect defender"]
            egos = set(rows["STAMP"])
            assert faulty not in egos and egos <= {USER, A4}  # an ego is never scored under its own type's faults
    clean = block["none"]["none"]
    assert clean["perfect defender"] == clean["STAMP"]  # no faulty message: the defender fuses everything
    for faulty in (USER, A4):  # a sender that sends nothing: STAMP is the perfect defender
        assert block[faulty]["silent"]["perfect defender"] == block[faulty]["silent"]["STAMP"]
        defended = {label: rows["perfect defender"] for label, rows in block[faulty].items()}
        assert all(d == defended["halved"] for d in defended.values())  # whatever the fault: the clean ones fused
    checks = data["checks"]
    assert {"guard_vs_alone", "guard_vs_defender", "guard_vs_stamp_clean"} <= set(checks)
    assert "guard_minus_defender" in checks["guard_vs_defender"] and "skipped" in checks["guard_vs_alone"]
    families = data["results"]["guard"]["families"]
    assert {f: v["faults"] for f, v in families.items()} == {
        "time": ["stale"],
        "levels": ["amplify"],
        "optimised": ["pgd"],
    }
    assert families["time"]["sigmas"]["sigma=0.0"]["detection_rate"] == 1.0  # stale: refused by the freshness window
    assert "perfect defender" in r.output and "per corruption family" in r.output
    decisions = data["results"]["guard"]["decisions"]["sigma=0.0"]
    stale = decisions["stale"]["faulty"]
    assert stale["messages"] >= 1 and stale["by"] == {
        "stale": stale["messages"]
    }  # the freshness window refuses them all
    assert (
        decisions["halved"]["faulty"]["messages"] > stale["messages"]
    )  # the first scene has no previous message to replay
    assert decisions["pgd"]["faulty"]["messages"] == decisions["halved"]["faulty"]["messages"]
    assert "none" in decisions and decisions["none"]["clean"]["messages"] >= 1
    assert set(data["guards"]) == {USER, A4} and "plausibility" in data["guards"][A4]
    assert sorted(data["guards"][A4]["calibration"]["members"]) == sorted([USER, A4])
    assert "STAMP + guard" in r.output and "halved" in r.output
    log = [json.loads(line) for line in (tmp_path / "decisions.jsonl").read_text().splitlines()]
    assert len(log) == sum(k["messages"] for per_fault in decisions.values() for k in per_fault.values())
    assert all(r["reason"] == "stale" and r["age_s"] > 0.2 for r in log if r["fault"] == "stale")
    assert all("atypicality" in r and "agreement" in r for r in log if r["fault"] == "halved")


def test_the_pgd_fault_raises_the_protocol_models_loss_within_its_bound(tiny_zoo):
    """A compromised member's message, optimised against the published protocol model on the receiver's view."""
    import numpy as np
    import torch

    from stamp_deploy.models.agent import FeatureBatch
    from stamp_deploy.world.dataset import first_scenes
    from stamp_deploy.world.loader import collate_scenes
    from stamp_deploy.zoo.registry import load_model

    proto = load_model("protocol", tiny_zoo["zoo"]).eval()
    batch = collate_scenes(first_scenes("test", 1, tiny_zoo["root"]))
    poses = batch.lidar_pose.numpy()
    with torch.no_grad():
        f = proto.encode(batch)
    msg, receiver = Outgoing(f[1:2], poses[1], 0.0, "cav-1"), Outgoing(f[0:1], poses[0], 0.0, "cav-0")
    ctx = FaultContext(0, None, torch.Generator().manual_seed(0), proto.feature_spec, proto, receiver, batch, 1)
    bad = BUILTIN["pgd"](msg, ctx)
    sub, targets = FeatureBatch.of_agents(batch, [0, 1]), proto.head.targets(batch.scenes, [0], [[1]])

    def loss(m):
        with torch.no_grad():
            return float(proto.head.loss(proto.decode(proto.fuse(torch.cat([f[0:1], m]), sub, poses[:2])), targets)[0])

    std = f[1:2].flatten(2).std(2, unbiased=False)[..., None, None]
    assert bad.feature.shape == msg.feature.shape and bad.pose is msg.pose and bad.timestamp == msg.timestamp
    assert bool(((bad.feature - msg.feature).abs() <= 0.3 * std + 1e-5).all())  # within 0.3 std per channel
    assert loss(bad.feature) > loss(msg.feature)
    with pytest.raises(ValueError, match="needs the protocol model"):
        BUILTIN["pgd"](msg, FaultContext(0, None, torch.Generator(), proto.feature_spec))
    assert np.isfinite(loss(bad.feature))


def test_an_export_calibrates_its_guard_on_the_groups_members_when_given_their_fits(fits, tiny_zoo, tmp_path):
    from stamp_deploy.export.exporter import export_pack
    from stamp_deploy.pack.manifest import load_manifest

    a4, user = fits / A4, fits / USER.replace(":", ".")
    common = dict(golden_samples=1, guard_scenes=2, root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    alone = export_pack(a4, tmp_path / "alone", **common).guard
    group = export_pack(a4, tmp_path / "group", guard_members=[user, a4], **common).guard
    assert alone.calibration["members"] == [A4] and set(alone.model_floors) == {A4}
    assert sorted(group.calibration["members"]) == sorted([A4, USER])  # a4 itself counted once
    assert set(group.model_floors) == {A4, USER}
    assert group.calibration["seconds"]["total"] > 0 and group.calibration["split"] == "val"
    # the profile travels in the manifest as a typed record and comes back equal
    assert load_manifest(tmp_path / "group").guard == group


def test_an_interrupted_run_continues_from_its_checkpoint_to_the_same_result(fits, tiny_zoo, tmp_path, monkeypatch):
    from stamp_deploy.evaluate.robust import evaluate_robust, robust_setting
    from stamp_deploy.world.dataset import first_scenes

    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    rs = robust_setting(
        fits=fits, agents=[USER, A4], faults=["amplify", "replay"], guard_scenes=1, root=tiny_zoo["root"]
    )
    scenes = first_scenes("test", 2, tiny_zoo["root"])
    whole_log, part_log, ckpt = [], [], tmp_path / "robust.ckpt"
    whole = evaluate_robust(rs, scenes, sigmas=(0.0,), log=whole_log)

    def stop_after_first(n):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate_robust(rs, scenes, sigmas=(0.0,), log=part_log, checkpoint=ckpt, progress=stop_after_first)
    assert ckpt.exists() and len(part_log) < len(whole_log)
    resumed_log, seen = [], []
    resumed = evaluate_robust(rs, scenes, sigmas=(0.0,), log=resumed_log, checkpoint=ckpt, progress=seen.append)
    assert seen == [1, 1]  # the first scene counted from the checkpoint, the second evaluated
    strip = lambda r: {k: v for k, v in r.items() if k != "guard"} | {"decisions": r["guard"]["decisions"]}  # noqa: E731
    assert strip(resumed) == strip(whole)  # timings aside, the same result
    assert resumed_log == whole_log
    first = evaluate_robust(rs, scenes[:1], sigmas=(0.0,))
    with pytest.raises(KeyboardInterrupt):  # a fresh checkpoint of one scene, then: the result of that scene at once
        evaluate_robust(rs, scenes, sigmas=(0.0,), checkpoint=tmp_path / "one.ckpt", progress=stop_after_first)
    assert strip(evaluate_robust(rs, scenes[:1], sigmas=(0.0,), checkpoint=tmp_path / "one.ckpt")) == strip(first)
    with pytest.raises(ValueError, match="holds 2 scenes, more than the 1 asked"):
        evaluate_robust(rs, scenes[:1], sigmas=(0.0,), checkpoint=ckpt)
    with pytest.raises(ValueError, match="written by another run"):
        evaluate_robust(rs, scenes, sigmas=(0.0, 0.4), checkpoint=ckpt)


def test_every_ego_of_a_group_is_calibrated_on_its_clean_traffic_once_with_a_floor_per_sender_model(
    fits, tiny_zoo, monkeypatch
):
    from stamp_deploy.evaluate.robust import robust_setting
    from stamp_deploy.export.guard_profile import FLOOR_QUANTILE, MIN_SCORES

    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    rs = robust_setting(fits=fits, agents=[USER, A4], faults=["shift"], guard_scenes=6, root=tiny_zoo["root"])
    profiles = [g.profile for g in rs.guards.values()]
    assert profiles[0].plausibility == profiles[1].plausibility  # one protocol distribution for every ego
    assert profiles[0].basis == profiles[1].basis
    for ego, guard in rs.guards.items():
        p = guard.profile
        assert set(p.model_floors) == {USER, A4}, ego
        for ref, floors in p.model_floors.items():
            scores = p.calibration["scores"][ref]
            for test in ("agreement", "registration", "texture"):
                if scores[test]["n"] >= MIN_SCORES:  # its own floor: below its clean quantile, never off
                    assert getattr(floors, test) <= scores[test]["p02"] and getattr(floors, test) > -1.0
        assert p.calibration["rules"]["floor_quantile"] == FLOOR_QUANTILE
