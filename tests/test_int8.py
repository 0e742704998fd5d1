"""int8 packs: static QDQ quantization calibrated on real training features, loaded by the engine, and
verified by the downstream task metric rather than elementwise."""

import json

import numpy as np
import onnx
import pytest

from stamp_deploy.export.exporter import export_pack
from stamp_deploy.export.parity import int8_task_report, parity_report
from stamp_deploy.pack.integrity import require_intact
from stamp_deploy.pack.manifest import PackError
from stamp_deploy.runtime.engine import Engine, EngineError


@pytest.fixture(scope="module")
def pack8(tiny_fit, tiny_zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "p"
    export_pack(tiny_fit, out, int8=True, calib_scenes=3, task_scenes=2, root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    return out


def test_int8_twins_are_intact_quantized_and_recorded(pack8):
    m = require_intact(pack8)  # the integrity checks of every pack: default domain only, graphs match the manifest
    assert set(m.models) == {
        "adapter",
        "reverter",
        "reverter_warp",
        "adapter.int8",
        "reverter.int8",
        "reverter_warp.int8",
    }
    for role in ("adapter", "reverter"):
        e32, e8 = m.models[role], m.models[f"{role}.int8"]
        assert e8.precision == "int8-qdq" and e8.file == f"{role}.int8.onnx" and e8.opset == e32.opset
        assert (e8.inputs, e8.output) == (e32.inputs, e32.output)  # same float32 contract
        assert e8.size_bytes < e32.size_bytes and 0 < e8.num_parameters
        g = onnx.load(str(pack8 / e8.file))
        ops = {n.op_type for n in g.graph.node}
        assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
        assert {o.domain for o in g.opset_import} <= {"", "ai.onnx"}
        conv_weights = [t for t in g.graph.initializer if t.data_type == onnx.TensorProto.INT8]
        assert conv_weights, "weights stored as int8"
        dq_axes = [
            a.i for n in g.graph.node if n.op_type == "DequantizeLinear" for a in n.attribute if a.name == "axis"
        ]
        assert dq_axes, "per-channel weight scales"
    info = m.int8
    assert info["format"] == "QDQ" and info["calibration_data"] == {"split": "train", "scenes": 3}
    t = info["task_metric"]
    assert t["tolerance"] == 0.01 and max(t["abs_difference"].values()) <= 0.01 and set(t) >= {"fp32", "int8", "scenes"}


def test_engine_runs_the_int8_twins(pack8, tmp_path):
    import shutil

    from safetensors.numpy import load_file

    e8, e32 = (
        Engine(precision="int8", accept_unsigned=True, freshness_s=None, guard=False),
        Engine(),
    )  # a lab: an unsigned random map stamped 0.0
    e8.load(pack8), e32.load(pack8)
    name = e8.for_group("protocol").name
    golden = load_file(str(pack8 / "golden.safetensors"))
    x = golden["adapter.input"][:1]
    ref, got = e32.run(name, "adapter", x), e8.run(name, "adapter", x)
    assert got.shape == ref.shape and np.abs(got - ref).max() <= 0.1 * np.abs(ref).max()
    wire = e8.adapt("protocol", x, sender="a", pose=[0] * 6, timestamp=0.0, codec="int8")
    assert e8.receive([wire], [0] * 6).features.shape == (1, 96, 32, 32)
    plain = tmp_path / "plain"  # the same pack without its int8 twins
    shutil.copytree(pack8, plain)
    m = json.loads((plain / "manifest.json").read_text())
    for key in ("adapter.int8", "reverter.int8", "reverter_warp.int8"):
        (plain / m["models"][key]["file"]).unlink()
        del m["files"][m["models"].pop(key)["file"]]
    m["int8"] = None
    (plain / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PackError, match=r"no adapter.int8 model \(export it with --int8\)"):
        Engine(precision="int8").load(plain)
    with pytest.raises(EngineError, match="precision 'bf16'"):
        Engine(precision="bf16")


def test_the_engine_checks_int8_twins_on_the_cpu_that_loads_them(pack8, tmp_path):
    """The golden error of every int8 twin, measured at export with the CPU named, is measured again on load: above
    the manifest's tolerance the twins are refused with the reason, or replaced by the fp32 models when told to."""
    import shutil

    check = require_intact(pack8).int8["golden_check"]
    keys = {"adapter.int8", "reverter.int8", "reverter_warp.int8"}
    assert set(check["max_rel"]) == set(check["load_tolerance"]) == keys and "core" in check["cpu"]
    assert all(check["load_tolerance"][k] >= 1.1 * check["max_rel"][k] for k in keys)
    assert Engine(precision="int8").load(pack8).fallback is None  # holds on this CPU (AVX2 without VNNI included)

    strict = tmp_path / "strict"
    shutil.copytree(pack8, strict)
    m = json.loads((strict / "manifest.json").read_text())
    m["int8"]["golden_check"]["load_tolerance"]["reverter.int8"] = 1e-9
    (strict / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        PackError,
        match=r"int8 twins refused on this CPU: reverter.int8 error [0-9.e-]+ of the largest "
        r"output > 1e-09 \(measured on .*core",
    ):
        Engine(precision="int8").load(strict)
    pack = Engine(precision="int8", int8_fallback="fp32").load(strict)
    assert pack.fallback.startswith("int8 twins refused on this CPU, running fp32: reverter.int8 error")
    assert {e.precision for e in pack.entries.values()} == {"fp32"}
    del m["int8"]["golden_check"]
    (strict / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PackError, match="records no golden check of its int8 twins"):
        Engine(precision="int8").load(strict)
    with pytest.raises(EngineError, match="int8_fallback 'fp16'"):
        Engine(precision="int8", int8_fallback="fp16")


def test_verify_judges_int8_by_the_task_metric_and_reports_elementwise_too(pack8, tiny_zoo, monkeypatch):
    from typer.testing import CliRunner

    from stamp_cli.main import app

    m = require_intact(pack8)
    report = parity_report(pack8, m)
    assert report["ok"]
    for key in ("adapter.int8", "reverter.int8", "reverter_warp.int8"):
        r = report["models"][key]
        assert "task metric" in r["tolerance"] and all(
            d["ok"] is None and d["max_abs"] >= 0 for d in r["checks"].values()
        )
    t = int8_task_report(pack8, m, scenes=2, root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    assert t["ok"] and t["scenes"] == 2 and t["tolerance"] == 0.01
    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    monkeypatch.setenv("COLUMNS", "250")
    args = ["verify", str(pack8), "--task-scenes", "2", "--root", str(tiny_zoo["root"])]
    r = CliRunner().invoke(app, [*args, "--json"])
    assert r.exit_code == 0, r.output[-2000:]
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["int8_task_metric"]["ok"] and rep["parity"]["models"]["adapter.int8"]["checks"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0 and "int8 task metric on 2 test scenes" in r.output and "info adapter.int8" in r.output, (
        r.output
    )


# --------------------------------------------------------------------------- the bandwidth bench (over the same pack)

A4 = "agent4-lidar-pillars-pyramid-dynamic"
TWIN = "tests.test_int8:tiny_a4"


def tiny_a4():
    """A second vehicle type for the bench: the tiny zoo's agent4 under another name (``$STAMP_ZOO``)."""
    import os

    from stamp_deploy.zoo.registry import load_model

    return load_model(A4, os.environ["STAMP_ZOO"])


def test_bandwidth_bench_on_a_tiny_zoo(pack8, tiny_fit, tiny_zoo, tmp_path, monkeypatch):
    import shutil

    from stamp_deploy.cfa.job import fit_dir_name
    from stamp_deploy.evaluate.bandwidth import RowSpec, bandwidth_bench, bandwidth_plot
    from stamp_deploy.export.exporter import default_pack_name

    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    for name in (A4, TWIN):  # the same fitted pair and pack serve both types (packs current: no export)
        shutil.copytree(tiny_fit, tmp_path / "fits" / "protocol" / fit_dir_name(name))
        shutil.copytree(pack8, tmp_path / "packs" / default_pack_name(name, "protocol"))
    rows = [
        RowSpec("protocol", "fp32"),
        RowSpec("protocol", "int8"),
        RowSpec("protocol", "sparse-int8", 250.0),
        RowSpec("protocol", "sparse-fp16", 31.25),
        RowSpec("protocol", "fp32", precision="int8"),
    ]
    kw = dict(
        agents=[A4, TWIN],
        fits_root=tmp_path / "fits",
        packs_root=tmp_path / "packs",
        int8_packs_root=tmp_path / "packs",
        root=tiny_zoo["root"],
    )
    r = bandwidth_bench(scenes=2, rows=rows, **kw)
    labels = [row["label"] for row in r["rows"]]
    assert labels == ["non-collab", "fp32", "int8", "sparse-int8 @250 KB", "sparse-fp16 @31.25 KB", "int8 packs, fp32"]
    by = {row["label"]: row for row in r["rows"]}
    assert by["fp32"]["bytes_paper_max"] > 4 * 2**20 and by["fp32"]["max_abs_delta"] == 0 and by["fp32"]["messages"] > 0
    assert by["int8"]["chosen"] == {"int8": by["int8"]["messages"]} and by["int8"]["density_mean"] == 1.0
    for label, kb in (("sparse-int8 @250 KB", 250.0), ("sparse-fp16 @31.25 KB", 31.25)):
        row = by[label]
        assert row["budget_bytes_zoo"] == int(kb * 1000 / 4) and row["bytes_zoo_max"] <= row["budget_bytes_zoo"]
        assert row["bytes_paper_max"] <= kb * 1000 and 0 < row["density_mean"] < 1
    assert set(by["int8"]["delta_vs_fp32"]) == {A4, TWIN} and r["zoo_shape"] == [1, 64, 64, 64]
    assert (
        by["int8 packs, fp32"]["precision"] == "int8"
        and by["int8 packs, fp32"]["bytes_paper_max"] == by["fp32"]["bytes_paper_max"]
    )
    png = bandwidth_plot(r, tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="first row must be the reference"):
        bandwidth_bench(scenes=1, rows=rows[1:], **kw)
