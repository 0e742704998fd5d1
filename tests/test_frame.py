"""`stamp bench frame` and `stamp bench flood`: a vehicle's whole frame through the engine on real packs, credentials
and an agent pack, every stage timed; and one flooded frame's cost, bounded by the engine's limits."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from stamp_cli.bench_frame import flood_markdown, frame_markdown
from stamp_cli.main import app
from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.export.flood import flood_bench
from stamp_deploy.export.frame import (
    RECEIVE_STAGES,
    STAGES,
    draw_frame,
    frame_bench,
    plausible_traffic,
    random_pack,
    sender_model,
    sender_poses,
    traffic_profile,
)
from stamp_deploy.export.verify import verify_pack
from stamp_deploy.runtime.guard import Guard, message_theta
from stamp_deploy.runtime.reception import Limits
from stamp_deploy.spec import FeatureSpec

LOCAL, PROTO = FeatureSpec.square(16, 16, 51.2), FeatureSpec.square(8, 32, 51.2)


def test_frame_bench_times_the_whole_frame_for_one_and_two_groups(tmp_path):
    r = frame_bench(threads=1, runs=1, ks=(1, 3), local=LOCAL, protocol=PROTO)
    assert [(f["k"], f["groups"]) for f in r["frames"]] == [(1, 1), (3, 1), (3, 2)]
    assert r["shapes"] == {"local": [16, 16, 16], "protocol": [8, 32, 32]} and r["matmul_gflops_fp32"] > 0
    for f in r["frames"]:
        ms, k = f["ms"], f["k"]
        assert f["accepted"] == k and f["refused"] == [] and f["guard_judged"], f  # every message through the guard
        assert f["same_features"]  # the stages timed one by one compute what the receive returns
        assert all(ms[s] > 0 for s in STAGES if s != "warp") and ms["warp"] >= 0 and ms["receive"] > 0
        assert f["total_ms"] == pytest.approx(
            sum(ms[s] for s in ("adapter", "encode", "sign", "receive", "fuse_decode")), abs=0.02
        )
        assert ms["rest"] == pytest.approx(ms["receive"] - sum(ms[s] for s in RECEIVE_STAGES), abs=0.02)
        gflop = r["gflop"]
        floor = (
            (f["groups"] * gflop["adapter"] + k * gflop["reverter"] + gflop["fuse_decode"][str(k)])
            / r["matmul_gflops_fp32"]
            * 1e3
        )
        assert f["floor_ms"] == pytest.approx(floor, rel=0.02) and f["total_over_floor"] > 0
        assert f["total_over_frame"] == pytest.approx(f["total_ms"] / 100, abs=0.001)
        assert f["guard_over_reverter"] == pytest.approx(ms["guard"] / ms["reverter"], rel=0.02)
    assert r["gflop"]["fuse_decode"]["3"] > r["gflop"]["fuse_decode"]["1"] > 0  # the fusion layer runs per agent
    assert frame_markdown(r).count("\n") == 1 + len(r["frames"])
    png = draw_frame(r, tmp_path / "frame.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_bench_traffic_passes_every_test_of_its_guard_and_a_shifted_map_does_not():
    rng = np.random.default_rng(1)
    own = rng.standard_normal(PROTO.shape).astype(np.float32)
    poses = sender_poses(4, rng)
    traffic = plausible_traffic(own, poses, PROTO, rng)
    frame = [(traffic[i], poses[i], sender_model(i)) for i in range(4)]
    guard = Guard(traffic_profile(own, [frame], PROTO))
    views = [guard.view(f[0].astype(np.float32), message_theta(p, [0.0] * 6, PROTO), m) for f, p, m in frame]
    judged = guard.decide(views, own)
    assert all(j.accepted for j in judged), judged
    assert all(j.agreement is not None and j.registration is not None for j in judged)
    blind = guard.decide(views)  # without the ego's own view, the witnesses judge
    assert all(j.accepted for j in blind) and all(j.witness is not None for j in blind)
    shifted = guard.view(
        np.roll(traffic[0][0], 8, axis=2).astype(np.float32), message_theta(poses[0], [0.0] * 6, PROTO), sender_model(0)
    )
    assert not guard.decide([shifted, *views[1:]], own)[0].accepted


def test_flood_bench_bounds_what_one_frame_costs():
    over = Limits().max_messages + 6
    r = flood_bench(
        threads=1,
        one_sender=over,
        two_models=Limits().max_senders + 4,
        guard_counts=(2, 6),
        timeout_s=120,
        local=LOCAL,
        protocol=PROTO,
    )
    one, two = r["cases"]
    assert one["finished"] and two["finished"] and not one["torch_loaded"], r
    assert (one["messages"], one["accepted"]) == (over, 1)
    assert one["refused"] == {"superseded": Limits().max_messages - 1, "over-capacity": 6}
    assert two["accepted"] == Limits().max_senders and two["refused"] == {"over-capacity": 4}
    assert two["guard_judged"] == Limits().max_senders
    assert one["receive_s"] > 0 and one["peak_mib"] >= 0 and two["rss_before_mib"] > 0
    assert [g["messages"] for g in r["guard_alone"]] == [2, 6] and all(
        g["accepted"] == g["messages"] for g in r["guard_alone"]
    )
    assert "one-sender" in flood_markdown(r) and "guard alone" in flood_markdown(r)


def test_the_random_pack_of_the_bench_is_a_real_pack(tmp_path):
    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    pack = random_pack(tmp_path / "p", pair, "g--random", "g")
    report = verify_pack(pack)
    assert report["integrity"]["ok"] and report["parity"]["ok"], report
    assert set(report["parity"]["models"]) == {"adapter", "reverter", "reverter_warp"}
    assert json.loads((pack / "manifest.json").read_text())["agent"]["ref"] == "random"


def test_bench_frame_and_flood_refuse_bad_options():
    out = CliRunner().invoke(app, ["bench", "frame", "--k", "0"])
    assert out.exit_code != 0 and "every --k must be >= 1" in out.output
    out = CliRunner().invoke(app, ["bench", "flood", "--one-sender", "0"])
    assert out.exit_code != 0 and "must be >= 1" in out.output
