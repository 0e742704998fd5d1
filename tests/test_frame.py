"""`stamp bench frame`: the per-frame path through the engine on real packs, every stage timed, against the floor."""

import json

import pytest
from typer.testing import CliRunner

from stamp_cli.main import app
from stamp_deploy.export.frame import STAGES, draw_frame, frame_bench, random_pack
from stamp_deploy.export.verify import verify_pack
from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.spec import FeatureSpec

LOCAL, PROTO = FeatureSpec.square(16, 16, 51.2), FeatureSpec.square(8, 32, 51.2)


def test_frame_bench_times_every_stage_for_one_and_two_groups(tmp_path):
    r = frame_bench(threads=1, runs=1, ks=(1, 3), local=LOCAL, protocol=PROTO)
    assert [(f["k"], f["groups"]) for f in r["frames"]] == [(1, 1), (3, 1), (3, 2)]
    assert r["shapes"] == {"local": [16, 16, 16], "protocol": [8, 32, 32]} and r["matmul_gflops_fp32"] > 0
    for f in r["frames"]:
        ms = f["ms"]
        assert all(ms[s] > 0 for s in (*STAGES, "receive_many")) and ms["warp"] >= 0
        assert f["total_ms"] == pytest.approx(ms["adapter"] + ms["encode"] + ms["receive_many"], abs=0.02)
        floor = (r["gflop"]["adapter"] + f["k"] * r["gflop"]["reverter"]) / r["matmul_gflops_fp32"] * 1e3
        assert f["floor_ms"] == pytest.approx(floor, rel=0.02) and f["total_over_floor"] > 0
    assert "not timed" in r["fuse_decode"]
    png = draw_frame(r, tmp_path / "frame.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_random_pack_of_the_bench_is_a_real_pack(tmp_path):
    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    pack = random_pack(tmp_path / "p", pair, "g--random", "g")
    report = verify_pack(pack)
    assert report["integrity"]["ok"] and report["parity"]["ok"], report
    assert set(report["parity"]["models"]) == {"adapter", "reverter", "reverter_warp"}
    assert json.loads((pack / "manifest.json").read_text())["agent"]["ref"] == "random"


def test_bench_frame_refuses_bad_options():
    out = CliRunner().invoke(app, ["bench", "frame", "--k", "0"])
    assert out.exit_code != 0 and "every --k must be >= 1" in out.output
