"""The vehicle engine on real packs: adapt -> message -> receive, in onnxruntime, without torch."""

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from stamp_deploy.cfa.job import load_pair
from stamp_deploy.export.exporter import export_pack
from stamp_deploy.geometry.pose import bev_affine_theta, relative_transform
from stamp_deploy.geometry.warp import warp_features
from stamp_deploy.pack.manifest import PackError
from stamp_deploy.runtime.engine import Engine, EngineError
from stamp_deploy.runtime.message import Message, decode, encode

A4 = "agent4-lidar-pillars-pyramid-dynamic"


@pytest.fixture(scope="module")
def packs(tiny_zoo, tiny_fit, tmp_path_factory):
    base = tmp_path_factory.mktemp("engine")
    kw = dict(root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    export_pack(tiny_fit, base / "p-main", fp16=True, task_scenes=2, **kw)
    export_pack(tiny_fit, base / "p-other", name="other--a4", group="other", **kw)
    return {"main": base / "p-main", "other": base / "p-other", "fit": tiny_fit}


def test_runtime_path_does_not_import_torch():
    code = "import sys, stamp_deploy.runtime.engine, stamp_deploy.runtime.message; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_adapt_and_receive_equal_torch(packs):
    engine = Engine(accept_unsigned=True, freshness_s=None, guard=False)  # a lab: random maps, fixed timestamps
    pack = engine.load(packs["main"])
    assert engine.groups == {"protocol"}
    pair, _ = load_pair(packs["fit"])
    rng = np.random.default_rng(0)
    local = rng.standard_normal((1, 96, 32, 32), dtype=np.float32)
    sender_pose, ego_pose = [12.0, -4.0, 0.0, 0.0, 25.0, 0.0], [0.0, 1.0, 0.0, 0.0, -10.0, 0.0]
    wire = engine.adapt("protocol", local, sender="cav-7", pose=sender_pose, timestamp=12.5, dtype="float32")
    msg = decode(wire)
    assert (msg.protocol_id, msg.group, msg.sender, msg.timestamp) == ("stamp-sim", "protocol", "cav-7", 12.5)
    with torch.no_grad():
        ref_proto = pair.adapter(torch.from_numpy(local))
        assert np.abs(msg.feature - ref_proto.numpy()).max() < 1e-4
        reverted = pair.reverter(ref_proto)
        spec = pair.local
        theta = bev_affine_theta(relative_transform(np.array(sender_pose), np.array(ego_pose)), spec, spec)
        ref = warp_features(reverted, theta, (spec.height, spec.width)).numpy()
    frame = engine.receive([wire], ego_pose)
    got = frame.features
    assert frame.accepted == [0], frame.verdicts
    assert got.shape == (1, 96, 32, 32) and np.abs(got - ref).max() < 1e-4
    # batched receive equals one by one; fp16 on the wire stays close
    wire16 = engine.adapt("protocol", local, sender="cav-8", pose=ego_pose, timestamp=1.0)
    both = engine.receive([wire, wire16], ego_pose).features
    assert np.abs(both[0] - got[0]).max() < 1e-5
    assert np.abs(both[1] - engine.receive([wire16], ego_pose).features[0]).max() < 1e-5
    assert pack.name == "protocol--" + A4


def test_messages_that_do_not_fit_are_refused(packs):
    engine = Engine(accept_unsigned=True, freshness_s=None, guard=False)  # a lab: random maps, fixed timestamps
    engine.load(packs["main"])
    good = decode(
        engine.adapt("protocol", np.zeros((1, 96, 32, 32), np.float32), sender="a", pose=[0] * 6, timestamp=0.0)
    )
    f = good.feature

    def wire(**change):
        fields = dict(
            protocol_id=good.protocol_id,
            protocol_version=good.protocol_version,
            group=good.group,
            sender="a",
            timestamp=0.0,
            pose=(0.0,) * 6,
            feature=f,
        )
        fields.update(change)
        return encode(Message(**fields))

    cases = {
        "protocol 'stamp-sim-c16' v'1.0', group 'protocol' speaks 'stamp-sim' v'1.0'": wire(
            protocol_id="stamp-sim-c16"
        ),
        "holds no pack for group 'nobody'": wire(group="nobody"),
        "feature shape [1, 64, 32, 32], group 'protocol' expects [1, 64, 64, 64]": wire(
            feature=np.zeros((1, 64, 32, 32), np.float16)
        ),
    }
    frame = engine.receive([*cases.values(), b"\x00" * 40], [0] * 6)  # each refused with its reason; none raises
    assert [v.reason for v in frame.verdicts] == ["wrong-protocol", "no-pack", "wrong-shape", "malformed"]
    for message, verdict in zip(cases, frame.verdicts):
        assert message in verdict.text
    assert frame.features.shape == (0, 96, 32, 32) and frame.accepted == []
    with pytest.raises(EngineError, match="must be float32"):
        engine.run(engine.for_group("protocol").name, "adapter", np.zeros((1, 96, 32, 32), np.float64))
    with pytest.raises(EngineError, match=r"must have shape \[-1, 96, 32, 32\]"):
        engine.run(engine.for_group("protocol").name, "adapter", np.zeros((1, 95, 32, 32), np.float32))
    bad = np.zeros((1, 96, 32, 32), np.float32)
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(EngineError, match="NaN or infinite"):
        engine.adapt("protocol", bad, sender="a", pose=[0] * 6)


def test_many_packs_load_unload_and_threads(packs, tmp_path):
    engine = Engine(fp16=True)
    engine.load(packs["main"])
    with pytest.raises(PackError, match="no adapter.fp16 model"):
        engine.load(packs["other"])  # exported without --fp16
    engine32 = Engine()
    engine32.load(packs["main"])
    engine32.load(packs["other"])
    assert engine32.groups == {"protocol", "other"}
    with pytest.raises(EngineError, match="already served by pack"):
        import shutil

        clash = tmp_path / "clash"
        shutil.copytree(packs["other"], clash)
        m = json.loads((clash / "manifest.json").read_text())
        m["name"] = "other-b"
        (clash / "manifest.json").write_text(json.dumps(m))
        engine32.load(clash)
    engine32.unload("other--a4")
    assert engine32.groups == {"protocol"}
    with pytest.raises(EngineError, match="no pack named 'other--a4'"):
        engine32.unload("other--a4")
    # one session per model, Run from many threads at once
    name = engine32.for_group("protocol").name
    x = np.random.default_rng(1).standard_normal((2, 96, 32, 32), dtype=np.float32)
    ref = engine32.run(name, "adapter", x)
    errors, outs = [], []

    def worker():
        try:
            for _ in range(5):
                outs.append(np.array_equal(engine32.run(name, "adapter", x), ref))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(outs) == 30 and all(outs)


def test_a_tampered_pack_is_not_loaded(packs, tmp_path):
    import shutil

    p = tmp_path / "p"
    shutil.copytree(packs["main"], p)
    raw = bytearray((p / "reverter.onnx").read_bytes())
    raw[100] ^= 1
    (p / "reverter.onnx").write_bytes(bytes(raw))
    with pytest.raises(PackError, match="reverter.onnx: sha256 does not match"):
        Engine().load(p)


def test_broadcast_codecs_and_byte_budgets(packs):
    engine = Engine(accept_unsigned=True, freshness_s=None, guard=False)  # a lab: random maps, fixed timestamps
    engine.load(packs["main"])
    local = np.random.default_rng(3).standard_normal((1, 96, 32, 32), dtype=np.float32)
    ego = [1.0, 0.0, 0.0, 0.0, 5.0, 0.0]
    kw = dict(sender="cav-1", pose=[0.0] * 6, timestamp=1.0)
    ref = engine.receive([engine.adapt("protocol", local, dtype="float32", **kw)], ego).features
    assert engine.adapt("protocol", local, dtype="float16", **kw) == engine.adapt("protocol", local, codec="fp16", **kw)
    assert engine.adapt("protocol", local, **kw) == engine.adapt("protocol", local, codec="fp16", **kw)  # the default
    sizes = {}
    for codec, tol in (("fp32", 0.0), ("fp16", 1e-2), ("int8", 5e-2)):
        b = engine.broadcast("protocol", local, codec=codec, **kw)
        assert (b.encoding.codec, b.encoding.cells, b.encoding.bytes) == (codec, 64 * 64, len(b.wire))
        got = engine.receive([b.wire], ego).features
        assert np.abs(got - ref).max() <= tol * max(1.0, np.abs(ref).max())
        sizes[codec] = len(b.wire)
    assert sizes["fp32"] > 1.9 * sizes["fp16"] > 3.6 * sizes["int8"]
    cells = []
    for budget in (sizes["int8"], 60_000, 20_000):
        b = engine.broadcast("protocol", local, codec="sparse-int8", budget_bytes=budget, **kw)
        assert len(b.wire) <= budget and engine.receive([b.wire], ego).features.shape == ref.shape
        cells.append(b.encoding.cells)
    assert cells[0] == 4096 and 4096 > cells[1] > cells[2] > 0  # raising the threshold until it fits
    b = engine.broadcast("protocol", local, codec="auto", budget_bytes=60_000, **kw)
    assert b.encoding.codec == "sparse-int8" and "budget 60,000" in b.encoding.describe()
    with pytest.raises(EngineError, match="smaller than the smallest sparse-int8 message"):
        engine.broadcast("protocol", local, codec="sparse-int8", budget_bytes=500, **kw)
    with pytest.raises(EngineError, match="contradicts"):
        engine.adapt("protocol", local, dtype="float16", codec="int8", **kw)
    with pytest.raises(EngineError, match="unknown codec 'zstd'"):
        engine.broadcast("protocol", local, codec="zstd", **kw)


def test_the_pack_warps_in_its_graph_as_the_reference_warp_does(packs):
    """reverter_warp (reverter + AffineGrid + GridSample, one onnxruntime call) equals the torch reverter followed by
    F.grid_sample and the numpy reference warp, for warps that move cells off the grid and back."""
    from warp_reference import warp_features_np

    engine = Engine()
    name = engine.load(packs["main"]).name
    pair, _ = load_pair(packs["fit"])
    spec = pair.local
    rng = np.random.default_rng(4)
    x = rng.standard_normal((3, 64, 64, 64), dtype=np.float32)
    ego = np.array([2.0, 1.0, 0.0, 0.0, 10.0, 0.0])
    poses = [
        [10.0, -5.0, 0.0, 0.0, 40.0, 0.0],
        [-20.0, 3.0, 0.0, 0.0, -150.0, 0.0],
        list(ego),
    ]  # the last: the ego's own pose
    theta = np.stack([bev_affine_theta(relative_transform(np.array(p), ego), spec, spec) for p in poses]).astype(
        np.float32
    )
    got = engine.run(name, "reverter_warp", x, theta)
    reverted = engine.run(name, "reverter", x)
    with torch.no_grad():
        ref = warp_features(pair.reverter(torch.from_numpy(x)), theta, (spec.height, spec.width)).numpy()
    scale = np.abs(ref).max()
    assert np.abs(got - ref).max() <= 1e-4 * scale
    for k in range(3):
        assert np.abs(got[k] - warp_features_np(reverted[k], theta[k], (spec.height, spec.width))).max() <= 1e-4 * scale
    assert np.abs(got[2] - reverted[2]).max() <= 1e-4 * scale  # the identity warp leaves the map as it is
    assert (np.abs(got[1]) < 1e-12).mean() > 0.05  # turned by 160 degrees and moved 22 m: part of the grid is empty
    with pytest.raises(EngineError, match=r"takes 2 input\(s\) \(protocol_bev, theta\), got 1"):
        engine.run(name, "reverter_warp", x)
    with pytest.raises(EngineError, match=r"input theta must have shape \[-1, 2, 3\]"):
        engine.run(name, "reverter_warp", x, theta[:2])
    with pytest.raises(EngineError, match="input theta has NaN"):
        engine.run(name, "reverter_warp", x, np.full_like(theta, np.nan))


def test_receive_takes_the_messages_of_every_group_of_the_frame(packs):
    """Messages of two groups, interleaved: each group reverted in one batch, the results in the order given,
    each equal to receiving that message alone."""
    engine = Engine(accept_unsigned=True, freshness_s=None, guard=False)  # a lab: random maps, fixed timestamps
    engine.load(packs["main"])
    engine.load(packs["other"])
    rng = np.random.default_rng(5)
    ego = [3.0, -2.0, 0.0, 0.0, 20.0, 0.0]
    wires = []
    for i, group in enumerate(["protocol", "other", "protocol", "other", "other"]):
        local = rng.standard_normal((1, 96, 32, 32), dtype=np.float32)
        pose = [4.0 * i, -3.0, 0.0, 0.0, 30.0 * i, 0.0]
        wires.append(engine.adapt(group, local, sender=f"cav-{i}", pose=pose, timestamp=float(i)))
    both = engine.receive(wires, ego).features
    assert both.shape == (5, 96, 32, 32)
    for k, w in enumerate(wires):
        assert np.abs(both[k] - engine.receive([w], ego).features[0]).max() < 1e-5
    with pytest.raises(EngineError, match="ego_pose must be 6 finite numbers"):
        engine.receive(wires, [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    with pytest.raises(EngineError, match="messages must be a list"):
        engine.receive(wires[0], ego)
    none = engine.receive([], ego)
    assert none.features.shape == (0, 96, 32, 32) and none.verdicts == []
