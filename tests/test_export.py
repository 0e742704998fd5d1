"""Packs end to end: export a real fitted pair, verify it, and refuse broken or hostile packs."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import onnx
import pytest

from stamp_deploy.atomic import sha256_file
from stamp_deploy.export.exporter import export_pack
from stamp_deploy.export.parity import parity_report
from stamp_deploy.pack.integrity import check_pack, require_intact
from stamp_deploy.pack.manifest import PackError, load_manifest
from stamp_deploy.pack.signing import generate_keys

A4 = "agent4-lidar-pillars-pyramid-dynamic"
STAMP = str(Path(sys.executable).with_name("stamp"))


@pytest.fixture(scope="module")
def fit_dir(tiny_fit):
    return tiny_fit


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    return generate_keys(tmp_path_factory.mktemp("keys"))


@pytest.fixture(scope="module")
def pack(fit_dir, tiny_zoo, keys, tmp_path_factory):
    out = tmp_path_factory.mktemp("packs") / "p"
    export_pack(
        fit_dir,
        out,
        fp16=True,
        triton=True,
        sign_key=keys[0],
        task_scenes=2,
        root=tiny_zoo["root"],
        zoo=tiny_zoo["zoo"],
    )
    return out


def _copy(pack, tmp_path) -> Path:
    dst = tmp_path / "pack"
    shutil.copytree(pack, dst)
    return dst


def _rewrite_model(pack: Path, file: str, model_or_bytes) -> None:
    """Replace an ONNX file and update the manifest's digests, so that only the content check can catch it."""
    data = model_or_bytes if isinstance(model_or_bytes, bytes) else model_or_bytes.SerializeToString()
    (pack / file).write_bytes(data)
    m = json.loads((pack / "manifest.json").read_text())
    digest = sha256_file(pack / file)
    m["files"][file] = digest
    for e in m["models"].values():
        if e["file"] == file:
            e["sha256"], e["size_bytes"] = digest, len(data)
    (pack / "manifest.json").write_text(json.dumps(m))


def test_exported_pack_is_intact_and_matches_torch(pack, keys):
    manifest = require_intact(pack, trust=keys[1])
    assert set(manifest.models) == {
        "adapter",
        "reverter",
        "reverter_warp",
        "adapter.fp16",
        "reverter.fp16",
        "reverter_warp.fp16",
    }
    rw = manifest.models["reverter_warp"]
    assert [(t.name, t.shape) for t in rw.inputs] == [("protocol_bev", [-1, 64, 64, 64]), ("theta", [-1, 2, 3])]
    a = manifest.models["adapter"]
    assert (a.input.name, a.output.name) == ("local_bev", "protocol_bev") and a.input.shape == [-1, 96, 32, 32]
    assert a.output.shape == [-1, 64, 64, 64] and a.opset == 20
    assert manifest.protocol.id == "stamp-sim" and manifest.agent.ref == A4 and manifest.group == "protocol"
    assert manifest.fit["validation"]["feature_mse_adapt"] >= 0 and manifest.tools["onnxruntime"]
    assert not any(p.name.startswith(".tmp-") for p in pack.parent.iterdir())
    size32 = manifest.models["adapter"].size_bytes + manifest.models["reverter"].size_bytes
    size16 = manifest.models["adapter.fp16"].size_bytes + manifest.models["reverter.fp16"].size_bytes
    assert size16 < 0.6 * size32
    report = parity_report(pack, manifest)
    assert report["ok"], report
    checks = report["models"]["adapter"]["checks"]
    assert checks["random batch 2"]["max_abs"] <= 1e-4 and checks["golden (recorded torch output)"]["max_abs"] <= 1e-4
    warped = report["models"]["reverter_warp"]  # the warp in the graph, checked like every model of the pack
    assert warped["tolerance"] == "max_rel <= 0.0001" and all(c["ok"] for c in warped["checks"].values())
    assert set(warped["checks"]) == {
        "golden (recorded torch output)",
        "golden (rebuilt torch)",
        "random batch 1",
        "random batch 2",
    }
    assert report["models"]["reverter.fp16"]["checks"]["random batch 1"]["max_rel"] <= 1e-2
    assert max(manifest.fp16["task_metric"]["abs_difference"].values()) <= 0.005


def test_verify_cli_reports_per_output_differences(pack, keys):
    r = subprocess.run([STAMP, "verify", str(pack), "--trust", str(keys[1]), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["integrity"]["ok"] and rep["signed"]
    for key in ("adapter", "reverter", "adapter.fp16", "reverter.fp16"):
        for d in rep["parity"]["models"][key]["checks"].values():
            assert {"max_abs", "max_rel", "ok"} <= set(d)


def test_triton_layout_parses_and_matches_the_graph(pack):
    from google.protobuf import text_format
    from tritonclient.grpc import model_config_pb2

    manifest = load_manifest(pack)
    for role, entry in (("adapter", manifest.models["adapter"]), ("reverter", manifest.models["reverter"])):
        d = pack / "triton" / f"{manifest.name}.{role}"
        cfg = text_format.Parse((d / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())
        graph = onnx.load(str(d / "1" / "model.onnx"))
        assert (d / "1" / "model.onnx").read_bytes() == (pack / entry.file).read_bytes()
        assert cfg.name == f"{manifest.name}.{role}" and cfg.platform == "onnxruntime_onnx" and cfg.max_batch_size > 0
        (gi,), (go,) = graph.graph.input, graph.graph.output
        assert cfg.input[0].name == gi.name and cfg.output[0].name == go.name
        assert list(cfg.input[0].dims) == [d.dim_value for d in gi.type.tensor_type.shape.dim][1:]
        assert list(cfg.output[0].dims) == [d.dim_value for d in go.type.tensor_type.shape.dim][1:]
        assert cfg.input[0].data_type == model_config_pb2.TYPE_FP32


def _flip_byte(p):
    raw = bytearray((p / "adapter.onnx").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (p / "adapter.onnx").write_bytes(bytes(raw))


def _external_data(p):
    m = onnx.load(str(p / "adapter.onnx"))
    t = max(m.graph.initializer, key=lambda t: len(t.raw_data))
    t.ClearField("raw_data")
    t.data_location = onnx.TensorProto.EXTERNAL
    for k, v in (("location", "../../etc/passwd"), ("offset", "0"), ("length", "4096")):
        e = t.external_data.add()
        e.key, e.value = k, v
    _rewrite_model(p, "adapter.onnx", m)


def _garbage(p):
    _rewrite_model(p, "adapter.onnx", os.urandom(4096))


def _custom_domain(p):
    m = onnx.load(str(p / "reverter.onnx"))
    out = m.graph.output[0].name
    m.graph.node[-1].output[0] = "pre"
    m.graph.node.append(onnx.helper.make_node("Steal", ["pre"], [out], domain="com.evil"))
    m.opset_import.append(onnx.helper.make_opsetid("com.evil", 1))
    _rewrite_model(p, "reverter.onnx", m)


def _shape_lie(p):
    m = json.loads((p / "manifest.json").read_text())
    m["models"]["adapter"]["inputs"][0]["shape"] = [-1, 97, 32, 32]
    m["models"]["adapter"]["input_spec"]["channels"] = 97
    (p / "manifest.json").write_text(json.dumps(m))


def _missing(p):
    (p / "reverter.onnx").unlink()


def _extra(p):
    (p / "run_me.py").write_text("import os; os.system('echo pwned')\n")


def _edit_after_signing(p):
    m = json.loads((p / "manifest.json").read_text())
    m["group"] = "somebody-else"
    (p / "manifest.json").write_text(json.dumps(m, indent=2))


HOSTILE = {
    "flipped byte": (_flip_byte, "adapter.onnx: sha256 does not match the manifest"),
    "external data": (_external_data, "keeps its data outside the model (external data '../../etc/passwd')"),
    "garbage bytes": (_garbage, "adapter.onnx (adapter): not an ONNX model"),
    "custom domain": (_custom_domain, "uses operator domain(s) ['com.evil']"),
    "shape lie": (_shape_lie, "input shape is [-1, 96, 32, 32] in the graph, [-1, 97, 32, 32] in the manifest"),
    "missing file": (_missing, "reverter.onnx: listed in the manifest but missing"),
    "extra file": (_extra, "run_me.py: not listed in the manifest"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_broken_and_hostile_packs_are_refused(pack, tmp_path, case):
    damage, message = HOSTILE[case]
    p = _copy(pack, tmp_path)
    damage(p)
    manifest, problems = check_pack(p)
    assert any(message in line for line in problems), problems
    with pytest.raises(PackError, match="refused"):
        require_intact(p)


def test_a_manifest_edited_after_signing_is_refused(pack, keys, tmp_path):
    p = _copy(pack, tmp_path)
    _edit_after_signing(p)
    _, unsigned = check_pack(p)
    assert unsigned == []  # the edit is self-consistent: only the signature can tell
    _, problems = check_pack(p, trust=keys[1])
    assert any("pack.sig: signature check failed" in line for line in problems), problems
    other = generate_keys(tmp_path / "other")
    _, problems = check_pack(pack, trust=other[1])
    assert any("signature check failed" in line for line in problems)
    r = subprocess.run(
        [STAMP, "verify", str(p), "--trust", str(keys[1])],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "300"},
    )
    assert r.returncode == 1 and "signature check failed" in r.stdout and "Traceback" not in r.stdout + r.stderr


def test_failed_export_leaves_no_half_pack(fit_dir, tiny_zoo, tmp_path):
    out = tmp_path / "packs" / "p"
    with pytest.raises(FileNotFoundError, match="no such signing key"):
        export_pack(fit_dir, out, sign_key=tmp_path / "nope.pem", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    assert not out.exists()
    with pytest.raises(PackError, match="pack name"):
        export_pack(fit_dir, out, name="../escape", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    # an existing pack is replaced in one step and nothing temporary remains
    export_pack(fit_dir, out, root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    first = load_manifest(out).created
    export_pack(fit_dir, out, name="p2", root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    assert load_manifest(out).name == "p2" and first
    assert sorted(x.name for x in out.parent.iterdir()) == ["p"]


def test_make_check_write_take_scenes_of_ones_own_and_give_what_export_pack_gives(fit_dir, tiny_zoo, tmp_path):
    from stamp_deploy.export.check import check_twin
    from stamp_deploy.export.make import load_fitted_pair, make_pack, make_twin
    from stamp_deploy.export.write import write_pack
    from stamp_deploy.world.dataset import first_scenes

    loaded = load_fitted_pair(fit_dir, tiny_zoo["zoo"])
    scenes = first_scenes("test", 2, root=tiny_zoo["root"])
    made = make_pack(loaded, scenes[:1])
    make_twin(made, "fp16")
    with pytest.raises(ValueError, match="int8 twins need calibration features"):
        make_twin(made, "int8")
    with pytest.raises(PackError, match="fp16 twins were not checked"):
        write_pack(tmp_path / "steps", loaded, made, "steps", "protocol")
    assert not (tmp_path / "steps").exists()
    cmp = check_twin(made, "fp16", loaded, scenes)
    assert cmp["scenes"] == 2 and cmp["tolerance"] == 0.005 and set(cmp) >= {"fp32", "fp16", "abs_difference"}
    from stamp_deploy.export.guard_profile import calibrate_guard

    ref = loaded.fit["agent"]["ref"]
    made.guard = calibrate_guard(
        ref, {ref: (loaded.agent, loaded.pair)}, first_scenes("val", 4, root=tiny_zoo["root"])
    ).to_dict()
    steps = write_pack(tmp_path / "steps", loaded, made, "steps", "protocol")
    assert steps.guard is not None and steps.guard.calibration["scenes"] == 4
    whole = export_pack(
        fit_dir,
        tmp_path / "whole",
        name="steps",
        fp16=True,
        golden_samples=1,
        task_scenes=2,
        guard_scenes=4,
        root=tiny_zoo["root"],
        zoo=tiny_zoo["zoo"],
    )
    assert steps.model_dump(exclude={"created"}) == whole.model_dump(exclude={"created"})
    for f in whole.files:
        assert (tmp_path / "steps" / f).read_bytes() == (tmp_path / "whole" / f).read_bytes(), f


def test_ensure_pack_exports_only_a_missing_or_stale_pack(fit_dir, tiny_zoo, tmp_path, monkeypatch):
    from safetensors.numpy import load_file, save_file

    from stamp_deploy.export.exporter import ensure_pack, pack_current

    monkeypatch.setenv("STAMP_ZOO", str(tiny_zoo["zoo"]))
    said: list[str] = []
    kw = dict(root=tiny_zoo["root"], say=said.append, guard_scenes=3)
    d = ensure_pack(fit_dir, tmp_path / "packs", A4, "g", **kw)
    assert (
        d == tmp_path / "packs" / f"g--{A4}"
        and load_manifest(d).group == "g"
        and said == [f"exporting {fit_dir} -> {d}; its guard calibrated on 3 validation scenes"]
    )
    before = (d / "manifest.json").stat().st_mtime_ns
    assert ensure_pack(fit_dir, tmp_path / "packs", A4, "g", **kw) == d and len(said) == 1  # current: left as it is
    assert (d / "manifest.json").stat().st_mtime_ns == before
    assert pack_current(d, fit_dir) and not pack_current(d, fit_dir, "fp16")  # no fp16 twins: not current for them
    refit = tmp_path / "refit"  # the same fit with other pair weights: the pack is stale
    shutil.copytree(fit_dir, refit)
    weights = load_file(str(refit / "pair.safetensors"))
    first = next(iter(weights))
    save_file({**weights, first: weights[first] + 1}, str(refit / "pair.safetensors"))
    assert ensure_pack(refit, tmp_path / "packs", A4, "g", **kw) == d and said[1].startswith(
        f"exporting {refit} -> {d};"
    )
    m = load_manifest(d)
    assert m.files[m.source.file] == sha256_file(refit / "pair.safetensors") and pack_current(d, refit)
