"""The pack contract as data: the I/O description of each pack kind, manifests holding FeatureSpecs, one Triton config."""

import json

import numpy as np
import pytest

from stamp_deploy.pack.agent_manifest import AgentManifest
from stamp_deploy.pack.io import (
    AGENT,
    DTYPES,
    PAIR,
    PRECISIONS,
    SERVED_ROLES,
    dtype_of_kserve,
    dtype_of_numpy,
    dtype_of_onnx,
    pack_io,
)
from stamp_deploy.pack.manifest import MANIFEST, Manifest, PackError, load_manifest
from stamp_deploy.pack.triton import model_config, served_config, to_pbtxt, triton_config
from stamp_deploy.spec import FeatureSpec

LOCAL = FeatureSpec.square(96, 32, 32.0)
PROTO = FeatureSpec.square(64, 64, 32.0)
H = "ab" * 32


def _tensor(name, spec):
    return {"name": name, "dtype": "float32", "shape": [-1, *spec.shape]}


def _inputs(io, spec):
    """The manifest's inputs of a role: its feature map, and for reverter_warp the (batch, 2, 3) theta."""
    return [
        _tensor(io.input.name, spec),
        *({"name": t.name, "dtype": "float32", "shape": [-1, *t.dims]} for t in io.inputs[1:]),
    ]


def _manifest(twins=("fp16",)) -> dict:
    models, files = {}, {}
    for key, role, twin in PAIR.keys():
        if twin is not None and twin.key not in twins:
            continue
        io = PAIR.model(role)
        src, dst = (LOCAL, PROTO) if role == "adapter" else (PROTO, LOCAL)
        file = PAIR.file(role, twin and twin.key)
        files[file] = H
        models[key] = {
            "file": file,
            "sha256": H,
            "size_bytes": 10,
            "opset": 20,
            "precision": PAIR.precision(twin and twin.key),
            "inputs": _inputs(io, src),
            "output": _tensor(io.output.name, dst),
            "input_spec": src.to_dict(),
            "output_spec": dst.to_dict(),
            "num_parameters": 5,
        }
    files.update({"golden.safetensors": H, "source/pair.safetensors": H})
    return {
        "schema_version": 2,
        "name": "protocol--a4",
        "group": "protocol",
        "created": "2026-01-01T00:00:00+00:00",
        "protocol": {
            "name": "protocol",
            "id": "stamp-sim",
            "version": "1.0",
            "weights_sha256": H,
            "feature_spec": PROTO.to_dict(),
        },
        "agent": {
            "ref": "a4",
            "model_sha256": H,
            "feature_spec": LOCAL.to_dict(),
            "task": "dynamic_seg",
            "main_metric": "iou/vehicle",
        },
        "models": models,
        "files": files,
        "golden": {"file": "golden.safetensors", "samples": 2, "split": "test"},
        "source": {"file": "source/pair.safetensors", "pair": {}},
        "num_parameters": {"adapter": 5, "reverter": 5, "total": 10},
        "fit": {},
        "fp16": None,
        "int8": None,
        "guard": None,
        "tools": {"stamp": "0"},
    }


def _load(tmp_path, data):
    (tmp_path / MANIFEST).write_text(json.dumps(data))
    return load_manifest(tmp_path)


def test_pair_and_agent_descriptions():
    assert (
        PAIR.roles == ("adapter", "reverter", "reverter_warp") and pack_io("pair") is PAIR and pack_io("agent") is AGENT
    )
    assert PAIR.networks == SERVED_ROLES == ("adapter", "reverter")
    a, r, rw = PAIR.model("adapter"), PAIR.model("reverter"), PAIR.model("reverter_warp")
    assert (a.input.name, a.output.name) == ("local_bev", "protocol_bev") == (r.output.name, r.input.name)
    assert (
        [t.name for t in rw.inputs] == ["protocol_bev", "theta"]
        and rw.inputs[1].dims == (2, 3)
        and rw.composes == "reverter"
    )
    assert [k for k, _, _ in PAIR.keys()] == [
        "adapter",
        "reverter",
        "reverter_warp",
        "adapter.fp16",
        "reverter.fp16",
        "reverter_warp.fp16",
        "adapter.int8",
        "reverter.int8",
        "reverter_warp.int8",
    ]
    assert PAIR.file("reverter", "int8") == "reverter.int8.onnx" and PAIR.file("adapter") == "adapter.onnx"
    assert PRECISIONS == ("fp32", "fp16-weights", "int8-qdq")
    assert (PAIR.twin("fp16").rtol, PAIR.twin("fp16").task_tolerance, PAIR.twin("int8").rtol) == (1e-2, 0.005, None)
    assert PAIR.twin("int8").task_tolerance == 0.01 and PAIR.atol == AGENT.atol == 1e-4
    fd = AGENT.model("fusion_decoder")
    assert (fd.file, fd.input.name, fd.input.dynamic_axes[0].name, fd.input.dynamic_axes[0].max) == (
        "fusion_decoder.onnx",
        "features",
        "agents",
        64,
    )
    with pytest.raises(KeyError, match="no model 'fusion'"):
        PAIR.model("fusion")
    with pytest.raises(KeyError, match="pack kind 'group'"):
        pack_io("group")


def test_one_dtype_map():
    for name, d in DTYPES.items():
        assert dtype_of_numpy(np.dtype(name)) is d and dtype_of_numpy(np.dtype(name).newbyteorder(">")) is d
        assert dtype_of_onnx(d.onnx) is d and dtype_of_kserve(d.kserve) is d and np.dtype(d.numpy).name == name
    assert (DTYPES["float32"].kserve, DTYPES["float16"].triton) == ("FP32", "TYPE_FP16")
    assert dtype_of_numpy(np.int8) is None and dtype_of_onnx(3) is None and dtype_of_kserve("BF16") is None


def test_manifest_holds_feature_specs_and_writes_what_it_read(tmp_path):
    m = _load(tmp_path, _manifest())
    assert m.agent.feature_spec == LOCAL and isinstance(m.protocol.feature_spec, FeatureSpec)
    assert m.models["adapter.fp16"].output_spec == PROTO and m.models["reverter"].input_spec == PROTO
    assert json.loads(m.to_json()) == _manifest() and Manifest.model_validate(json.loads(m.to_json())) == m


@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda d: d["agent"]["feature_spec"].update(channels=0),
            "agent.feature_spec: FeatureSpec.channels must be a positive integer, got 0",
        ),
        (lambda d: d["protocol"]["feature_spec"].update(depth=3), "protocol.feature_spec: unknown field(s) depth"),
        (
            lambda d: d["models"]["adapter"]["input_spec"].pop("x_max"),
            "models.adapter.input_spec: missing field(s) x_max",
        ),
        (
            lambda d: d["models"]["adapter"]["output_spec"].update(y_max=-40.0),
            "y_max (-40.0) must exceed y_min (-32.0)",
        ),
        (
            lambda d: d["models"]["adapter.fp16"].update(precision="int8-qdq"),
            "models.adapter.fp16: precision 'int8-qdq', expected 'fp16-weights'",
        ),
        (
            lambda d: d["models"].update(bogus=d["models"]["adapter"]),
            "models: unknown entry 'bogus' (expected adapter, reverter, reverter_warp and their .fp16/.int8 twins)",
        ),
        (lambda d: d["models"].update({"adapter.bf16": d["models"]["adapter"]}), "unknown entry 'adapter.bf16'"),
        (
            lambda d: d["models"]["reverter"]["inputs"][0].update(name="local_bev"),
            "models.reverter: inputs/output must be named protocol_bev -> local_bev",
        ),
        (
            lambda d: d["models"]["reverter"]["inputs"][0].update(dtype="int8"),
            "models.reverter.inputs.0.dtype: Input should be 'float32' or 'float16'",
        ),
        (
            lambda d: d["models"]["reverter_warp"]["inputs"].pop(),
            "models.reverter_warp: inputs/output must be named protocol_bev, theta -> local_bev",
        ),
        (
            lambda d: d["models"]["reverter_warp"]["inputs"][1].update(dtype="float16"),
            "models.reverter_warp: input theta dtype 'float16', expected one of float32",
        ),
        (
            lambda d: d["models"]["reverter_warp"]["inputs"][1].update(shape=[-1, 3, 3]),
            "models.reverter_warp: input theta shape [-1, 3, 3], expected [batch, 2, 3]",
        ),
        (lambda d: d.pop("models") and d.update(models={}), "models: missing 'adapter'"),
        (lambda d: d["models"].pop("reverter_warp"), "models: missing 'reverter_warp'"),
        (
            lambda d: d["models"].pop("reverter_warp.fp16"),
            "models: fp16 twins of adapter, reverter only; a pack holds the fp16 twin of every model",
        ),
    ],
)
def test_manifest_refuses_and_says_where(tmp_path, damage, message):
    data = _manifest()
    damage(data)
    with pytest.raises(PackError, match="manifest.json: ") as e:
        _load(tmp_path, data)
    assert message in str(e.value)


def test_agent_manifest_checks_its_io_against_the_description():
    spec = LOCAL.to_dict()
    data = {
        "schema_version": 1,
        "kind": "agent",
        "name": "a4",
        "created": "now",
        "agent": {"ref": "a4", "model_sha256": H, "feature_spec": spec, "task": None, "main_metric": "iou/vehicle"},
        "model": {
            "file": "fusion_decoder.onnx",
            "sha256": H,
            "size_bytes": 1,
            "opset": 20,
            "input": _tensor("features", LOCAL),
            "outputs": [{"name": "seg", "dtype": "float32", "shape": [1, 2, 64, 64]}],
            "max_agents": 64,
            "num_parameters": 1,
        },
        "files": {"fusion_decoder.onnx": H, "golden.safetensors": H},
        "golden": {"file": "golden.safetensors", "samples": 1, "split": "test"},
        "parity": {},
        "tools": {},
    }
    assert AgentManifest.model_validate(data).agent.feature_spec == LOCAL
    for change, message in (
        ({"max_agents": 65}, "max_agents 65 exceeds the agents axis bound 64"),
        ({"input": _tensor("local_bev", LOCAL)}, "input must be 'features' with a dynamic agent axis"),
    ):
        with pytest.raises(ValueError, match=message):
            AgentManifest.model_validate({**data, "model": {**data["model"], **change}})


@pytest.mark.parametrize("batch", [-1, 1])
def test_triton_pbtxt_and_served_json_are_one_config(tmp_path, batch):
    """config.pbtxt (in a pack) and GET .../config (stamp serve) parse to the same ModelConfig, up to what Triton fills in."""
    from google.protobuf import json_format, text_format
    from tritonclient.grpc import model_config_pb2

    d = _manifest()
    for t in (d["models"]["adapter"]["inputs"][0], d["models"]["adapter"]["output"]):
        t["shape"][0] = batch
    entry = _load(tmp_path, d).models["adapter"]
    text = triton_config("p.adapter", entry)
    pb = text_format.Parse(text, model_config_pb2.ModelConfig())
    served = json_format.ParseDict(
        served_config("p.adapter", entry.input, entry.output), model_config_pb2.ModelConfig()
    )
    assert served.backend == "onnxruntime" and served.version_policy.latest.num_versions == 1
    assert served.instance_group[0].name == "p.adapter"
    assert served.input[0].format == model_config_pb2.ModelInput.FORMAT_NONE
    served.ClearField("backend"), served.ClearField("version_policy"), served.instance_group[0].ClearField("name")
    served.input[0].ClearField("format")
    assert served == pb
    assert pb.max_batch_size == (8 if batch == -1 else 0)
    assert list(pb.input[0].dims) == ([96, 32, 32] if batch == -1 else [1, 96, 32, 32])
    assert pb.output[0].name == "protocol_bev" and pb.input[0].data_type == model_config_pb2.TYPE_FP32
    assert text == to_pbtxt(model_config("p.adapter", entry.input, entry.output))


@pytest.mark.parametrize(
    "name, message",
    [
        ("a" * 300 + ".onnx", "each part at most 255 bytes"),
        ("sub/" + "é" * 200 + ".onnx", "each part at most 255 bytes"),  # 400 bytes of UTF-8 in 205 characters
        ("adapter\x00.onnx", "must be printable"),
        ("adapter\n.onnx", "must be printable"),
    ],
)
def test_a_file_name_no_file_system_takes_is_refused_before_anything_is_opened(tmp_path, name, message):
    data = _manifest()
    data["files"][name] = "0" * 64
    with pytest.raises(PackError, match="manifest.json: ") as e:
        _load(tmp_path, data)
    assert message in str(e.value) and "a file name" in str(e.value)


def test_a_manifest_with_a_duplicate_key_or_a_nan_is_refused(tmp_path):
    text = json.dumps(_manifest())
    (tmp_path / MANIFEST).write_text(text[:-1] + ', "group": "another"}')  # the last of two keys would win
    with pytest.raises(PackError, match="duplicate key 'group'"):
        load_manifest(tmp_path)
    (tmp_path / MANIFEST).write_text(text.replace('"x_max": 32.0', '"x_max": NaN', 1))
    with pytest.raises(PackError, match="NaN is not a JSON number"):
        load_manifest(tmp_path)
