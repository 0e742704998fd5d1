"""`stamp bench runtime` and `stamp bench pack` write their measurements (values are machine-dependent; only
structure and internal consistency are checked here, targets belong to the JSON)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

STAMP = str(Path(sys.executable).with_name("stamp"))


@pytest.mark.slow
def test_bench_pack_and_runtime_write_json(tmp_path, tiny_zoo, tiny_fit):
    from stamp_deploy.export.exporter import export_pack

    pack = export_pack(tiny_fit, tmp_path / "pack", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    r = subprocess.run([STAMP, "bench", "pack", "--json", str(tmp_path / "size.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    size = json.loads((tmp_path / "size.json").read_text())
    assert size["pair_parameters"]["total"] == 260288  # the paper's shapes
    assert size["total"]["fp16_bytes"] < 0.55 * size["total"]["fp32_bytes"]
    env = {**os.environ, "STAMP_ZOO": str(tiny_zoo["zoo"])}
    r = subprocess.run(
        [
            STAMP,
            "bench",
            "runtime",
            "--pack",
            str(tmp_path / "pack"),
            "--runs",
            "2",
            "--packs",
            "4",
            "--json",
            str(tmp_path / "rt.json"),
        ],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rt = json.loads((tmp_path / "rt.json").read_text())
    for role in ("adapter", "reverter"):
        m = rt["models"][role]
        assert m["floor_ms"] > 0 and m["onnxruntime_fp32_ms"] > 0 and m["torch_eager_ms"] > 0
        assert m["onnxruntime_over_floor"] == pytest.approx(m["onnxruntime_fp32_ms"] / m["floor_ms"], rel=0.02)
        assert m["exported_over_floor"] == pytest.approx(m["onnxruntime_exported_ms"] / m["floor_ms"], rel=0.02)
        assert "Conv" in m["profile"] and sum(p["share"] for p in m["profile"].values()) == pytest.approx(1.0, abs=0.01)
    p = rt["packs"]
    assert p["loaded"] == 4 and p["http_round_trip_ms"] > 0 and pack.name
