"""`stamp serve` (KServe's ModelServer) on real packs, as a real server process on 127.0.0.1, driven by stock
tritonclient.http and tritonclient.grpc clients, raw HTTP and a Prometheus scrape.

The server always runs in its own process: kserve and tritonclient.grpc cannot be imported into one Python process
(both register the ``inference.*`` protobuf messages), and this process holds tritonclient.grpc.
"""

import http.client
import json
import os
import re
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import grpc
import numpy as np
import onnxruntime as ort
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
import typer
from prometheus_client.parser import text_string_to_metric_families
from tritonclient.grpc import service_pb2, service_pb2_grpc
from tritonclient.utils import InferenceServerException
from typer.testing import CliRunner

from stamp_cli.serve import serve
from stamp_deploy.export.exporter import export_pack
from stamp_deploy.pack.io import SERVED_ROLES
from stamp_deploy.pack.triton import MAX_BATCH
from stamp_deploy.runtime.engine import Engine
from stamp_deploy.runtime.oip import ProtocolError, split_body

STAMP = str(Path(sys.executable).with_name("stamp"))
HDR = "Inference-Header-Content-Length"
IO = {"adapter": ("local_bev", "protocol_bev"), "reverter": ("protocol_bev", "local_bev")}
ADDRESSES = re.compile(r"at http://(127\.0\.0\.1:\d+) \(REST\) and (127\.0\.0\.1:\d+) \(gRPC\)")


@pytest.fixture(scope="module")
def packs(tiny_zoo, tiny_fit, tmp_path_factory):
    base = tmp_path_factory.mktemp("serve")
    kw = {"root": tiny_zoo["root"], "zoo": tiny_zoo["zoo"]}
    main = export_pack(tiny_fit, base / "p-main", **kw)
    other = export_pack(tiny_fit, base / "p-other", name="other--a4", group="other", **kw)
    return {"main": (main.name, base / "p-main"), "other": (other.name, base / "p-other")}


def _start(*args: str) -> tuple[subprocess.Popen, str, str]:
    """`stamp serve ARGS --port 0 --grpc-port 0` in its own process; (process, REST host:port, gRPC host:port)."""
    proc = subprocess.Popen(
        [STAMP, "serve", *args, "--port", "0", "--grpc-port", "0", "--threads", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "COLUMNS": "400"},
    )
    lines = []
    for line in proc.stdout:
        lines.append(line)
        m = ADDRESSES.search(line)
        if m:
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, m.group(1), m.group(2)
    proc.kill()
    raise AssertionError("stamp serve did not start:\n" + "".join(lines))


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    assert proc.wait(timeout=60) == 0  # SIGTERM: a clean shutdown


@pytest.fixture(scope="module")
def server(packs):
    proc, rest, grpc = _start(str(packs["main"][1]), str(packs["other"][1]))
    yield {"rest": rest, "grpc": grpc}
    _stop(proc)


@pytest.fixture(scope="module")
def engine(packs):
    """The reference: the same packs in this process's engine, one thread as the server's."""
    e = Engine(threads=1)
    for _, path in packs.values():
        e.load(path)
    return e


def _x(engine, pack, role, batch=1, seed=0) -> np.ndarray:
    shape = engine.pack(pack).entries[role].input.shape[1:]
    return np.random.default_rng(seed).standard_normal((batch, *shape), dtype=np.float32)


def _http_infer(server, model, role, x, binary=True):
    c = httpclient.InferenceServerClient(server["rest"])
    inp = httpclient.InferInput(IO[role][0], list(x.shape), "FP32")
    inp.set_data_from_numpy(x, binary_data=binary)
    out = [httpclient.InferRequestedOutput(IO[role][1], binary_data=binary)]
    return c.infer(model, [inp], outputs=out).as_numpy(IO[role][1])


def _grpc_infer(server, model, role, x):
    c = grpcclient.InferenceServerClient(server["grpc"])
    inp = grpcclient.InferInput(IO[role][0], list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    return c.infer(model, [inp], outputs=[grpcclient.InferRequestedOutput(IO[role][1])]).as_numpy(IO[role][1])


def _raw(server, method, path, body=b"", headers=None):
    host, port = server["rest"].split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


def _announce(server, path, length: int, headers: dict):
    """Send only the head of a POST announcing a body of ``length`` bytes, and read the answer: a server that
    judges the body by its Content-Length answers without reading it (sending the body too would race the
    server's close against the client's last writes)."""
    host, port = server["rest"].split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    try:
        conn.putrequest("POST", path)
        for k, v in {**headers, "Content-Length": str(length)}.items():
            conn.putheader(k, v)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def _binary_request(x, name, datatype="FP32", shape=None, size=None, extra=b""):
    raw = x.tobytes()
    head = json.dumps(
        {
            "inputs": [
                {
                    "name": name,
                    "datatype": datatype,
                    "shape": shape or list(x.shape),
                    "parameters": {"binary_data_size": len(raw) if size is None else size},
                }
            ]
        }
    ).encode()
    return head + raw + extra, {HDR: str(len(head)), "Content-Type": "application/octet-stream"}


def test_the_vehicle_side_never_imports_kserve_and_the_server_no_torch():
    code = (
        "import sys, stamp_deploy.runtime.engine, stamp_deploy.runtime.oip, stamp_deploy.runtime.loadtest; "
        "print(sorted(m for m in ('kserve', 'fastapi', 'uvicorn', 'torch') if m in sys.modules)); "
        "import stamp_deploy.serve; print('torch' in sys.modules, 'kserve' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[:2] == ["[]", "False True"]


def test_protocol_rules_have_no_transport():
    """oip.py decides what requests mean; sockets, HTTP and server libraries belong to stamp_deploy/serve/."""
    import ast

    from stamp_deploy.runtime import oip

    tree = ast.parse(open(oip.__file__, encoding="utf-8").read())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    transport = {m for m in imported if m.split(".")[0] in ("http", "socket", "urllib", "kserve", "fastapi", "grpc")}
    assert not transport, transport


def test_metadata_over_rest_and_grpc_match_the_manifests(server, engine, packs):
    h, g = httpclient.InferenceServerClient(server["rest"]), grpcclient.InferenceServerClient(server["grpc"])
    assert h.is_server_live() and h.is_server_ready() and g.is_server_live() and g.is_server_ready()
    assert "model_repository_extension" in h.get_server_metadata()["extensions"]
    assert g.get_server_metadata(as_json=True)["name"] == h.get_server_metadata()["name"] == "kserve"
    served = set()
    for name, _ in packs.values():
        for role in SERVED_ROLES:
            model, entry = f"{name}.{role}", engine.pack(name).entries[role]
            served.add(model)
            want_in = {"name": entry.input.name, "datatype": "FP32", "shape": entry.input.shape}
            want_out = {"name": entry.output.name, "datatype": "FP32", "shape": entry.output.shape}
            assert h.is_model_ready(model) and g.is_model_ready(model)
            md = h.get_model_metadata(model)
            assert md["name"] == model and md["inputs"] == [want_in] and md["outputs"] == [want_out]
            gmd = g.get_model_metadata(model, as_json=True)
            assert gmd["name"] == model and [int(d) for d in gmd["inputs"][0]["shape"]] == entry.input.shape
            assert gmd["inputs"][0]["name"] == entry.input.name and gmd["outputs"][0]["datatype"] == "FP32"
    assert {m["name"] for m in h.get_model_repository_index()} == served  # reverter_warp is not served
    for model in (f"{name}.reverter_warp", "nope.adapter"):
        with pytest.raises(InferenceServerException, match="does not exist") as e:
            h.get_model_metadata(model)
        assert e.value.status() == "404"
        with pytest.raises(InferenceServerException) as e:
            g.get_model_metadata(model)
        assert e.value.status() == "StatusCode.NOT_FOUND"


@pytest.mark.parametrize("role", SERVED_ROLES)
def test_binary_inference_equals_onnxruntime_on_the_pack_file(server, engine, packs, role):
    for key in ("main", "other"):
        name, path = packs[key]
        opts = ort.SessionOptions()
        opts.use_per_session_threads = False  # this process's engine made onnxruntime's global thread pool
        session = ort.InferenceSession(
            str(path / engine.pack(name).entries[role].file), opts, providers=["CPUExecutionProvider"]
        )
        for batch in (1, 2):
            x = _x(engine, name, role, batch, seed=batch)
            plain = session.run(None, {IO[role][0]: x})[0]
            same = engine.run(name, role, x)
            for got in (
                _http_infer(server, f"{name}.{role}", role, x),
                _grpc_infer(server, f"{name}.{role}", role, x),
                _http_infer(server, f"{name}.{role}", role, x, binary=False),
            ):
                assert got.dtype == np.float32 and got.shape == plain.shape
                np.testing.assert_allclose(got, plain, rtol=0, atol=1e-5)
                assert np.array_equal(got, same)  # bit for bit what the engine computes


def _bad_requests(x, name):
    """{what: (path, body, headers, status, text in the error)} for the adapter of pack ``name``."""
    path = f"/v2/models/{name}.adapter/infer"
    nan = x.copy()
    nan[0, 3, 4, 5] = np.nan
    good, good_h = _binary_request(x, "local_bev")

    def as_json(**t):
        return json.dumps({"inputs": [{"name": "local_bev", "datatype": "FP32", "shape": list(x.shape), **t}]}).encode()

    return {
        "wrong shape": (path, *_binary_request(x[:, :, :16], "local_bev"), 400, "must have shape"),
        "wrong datatype": (path, *_binary_request(x.astype(np.float64), "local_bev", "FP64"), 400, "datatype FP32"),
        "batch over the limit": (
            path,
            *_binary_request(np.zeros((9, *x.shape[1:]), np.float32), "local_bev"),
            400,
            "shape",
        ),
        "NaN": (path, *_binary_request(nan, "local_bev"), 400, "NaN"),
        "wrong input name": (path, *_binary_request(x, "protocol_bev"), 400, "unexpected input"),
        "unknown model": (f"/v2/models/{name}.nope/infer", good, good_h, 404, "does not exist"),
        "unknown output": (
            path,
            json.dumps({"inputs": [], "outputs": [{"name": "x"}]}).encode(),
            {},
            400,
            "unknown output",
        ),
        "malformed JSON": (path, b'{"inputs": [', {"Content-Type": "application/json"}, 400, "malformed"),
        "too few values": (path, as_json(data=[1.0, 2.0]), {"Content-Type": "application/json"}, 400, "values"),
        "binary size larger than the body": (path, *_binary_request(x, "local_bev", size=x.nbytes + 4), 400, "add up"),
        "extra bytes after the tensor": (path, *_binary_request(x, "local_bev", extra=b"\0" * 8), 400, "add up"),
        "binary size not the shape's": (
            path,
            *_binary_request(x[:, :95], "local_bev", shape=list(x.shape)),
            400,
            "does not match",
        ),
        "header length over the body": (path, good, {HDR: str(len(good) + 1)}, 400, HDR),
    }


def _keep_serving(server, name, x, want, stop: threading.Event, seen: list) -> None:
    """A well-behaved client of each protocol, inferring until ``stop``; every answer or failure lands in ``seen``."""
    while not stop.is_set():
        for infer in (_http_infer, _grpc_infer):
            try:
                seen.append(np.array_equal(infer(server, f"{name}.adapter", "adapter", x), want))
            except Exception as exc:  # noqa: BLE001 (reported by the test)
                seen.append(repr(exc))


def test_bad_requests_are_refused_while_other_clients_keep_being_served(server, engine, packs):
    name = packs["main"][0]
    x = _x(engine, name, "adapter", seed=3)
    stop, seen = threading.Event(), []
    good = threading.Thread(target=_keep_serving, args=(server, name, x, engine.run(name, "adapter", x), stop, seen))
    good.start()
    try:
        for what, (target, body, headers, want_status, want_text) in _bad_requests(x, name).items():
            status, h, data = _raw(server, "POST", target, body, headers)
            assert status == want_status, (what, status, data)
            assert h["content-type"] == "application/json", what
            assert want_text in json.loads(data)["error"], (what, data)
        with pytest.raises(InferenceServerException, match="must have shape") as e:  # stock clients, wrong shape
            _http_infer(server, f"{name}.adapter", "adapter", x[:, :, :16])
        assert e.value.status() == "400"
        with pytest.raises(InferenceServerException, match="must have shape") as e:
            _grpc_infer(server, f"{name}.adapter", "adapter", x[:, :, :16])
        assert e.value.status() == "StatusCode.INVALID_ARGUMENT"
    finally:
        stop.set()
        good.join(120)
    assert len(seen) >= 2 and all(s is True for s in seen), seen


def _expected_shape(engine, name, role) -> str:
    """The shape an error names for the model's input: ``[1..MAX_BATCH, C, H, W]``."""
    return f"[1..{MAX_BATCH}, {', '.join(map(str, engine.pack(name).entries[role].input.shape[1:]))}]"


def test_a_scalar_input_is_refused_naming_the_input_over_both_protocols(server, engine, packs):
    name = packs["main"][0]
    model, want = f"{name}.adapter", f"input 'local_bev' must have shape {_expected_shape(engine, name, 'adapter')}"
    scalar = np.array(1.5, np.float32)
    as_json = json.dumps({"inputs": [{"name": "local_bev", "datatype": "FP32", "shape": [], "data": [1.5]}]}).encode()
    for body, headers in ((as_json, {"Content-Type": "application/json"}), _binary_request(scalar, "local_bev")):
        status, _, data = _raw(server, "POST", f"/v2/models/{model}/infer", body, headers)
        assert status == 400 and want in json.loads(data)["error"] and "scalar" in json.loads(data)["error"], data
    h, g = httpclient.InferenceServerClient(server["rest"]), grpcclient.InferenceServerClient(server["grpc"])
    for client, module, status in ((h, httpclient, "400"), (g, grpcclient, "StatusCode.INVALID_ARGUMENT")):
        inp = module.InferInput("local_bev", [], "FP32")
        inp.set_data_from_numpy(scalar)
        with pytest.raises(InferenceServerException, match=re.escape(want)) as e:
            client.infer(model, [inp])
        assert e.value.status() == status
    assert h.is_server_live() and g.is_server_live()


def _grpc_request(model, shape, datatype="FP32", raw=None, contents=None, shared_memory=False):
    """A ModelInferRequest of Triton's proto with one input 'local_bev', built field by field (stock clients check
    shapes and datatypes before sending; a hostile client does not)."""
    request = service_pb2.ModelInferRequest(model_name=model)
    tensor = request.inputs.add(name="local_bev", datatype=datatype, shape=shape)
    if contents is not None:
        tensor.contents.fp32_contents.extend(contents)
    if shared_memory:
        tensor.parameters["shared_memory_region"].string_param = "region"
    if raw is not None:
        request.raw_input_contents.append(raw)
    return request


def test_malformed_grpc_inputs_are_invalid_argument_naming_the_input(server, engine, packs):
    name = packs["main"][0]
    model, n = f"{name}.adapter", int(np.prod(engine.pack(name).entries["adapter"].input.shape[1:]))
    full = [1, *engine.pack(name).entries["adapter"].input.shape[1:]]
    cases = {
        "scalar, raw": (_grpc_request(model, [], raw=b"\0" * 4), "scalar"),
        "scalar, typed contents": (_grpc_request(model, [], contents=[1.0]), "scalar"),
        "negative dimension": (_grpc_request(model, [-1, *full[1:]], raw=b"\0" * 4 * n), "non-negative"),
        "unknown datatype": (_grpc_request(model, full, "XYZ", raw=b"\0" * 4 * n), "'XYZ' is not served"),
        "BYTES": (_grpc_request(model, [1], "BYTES", raw=b"\0\0\0\1a"), "'BYTES' is not served"),
        "BF16": (_grpc_request(model, full, "BF16", raw=b"\0" * 2 * n), "'BF16' is not served"),
        "FP16 where FP32 is declared": (_grpc_request(model, full, "FP16", raw=b"\0" * 2 * n), "datatype FP32"),
        "raw bytes short of the shape": (_grpc_request(model, full, raw=b"\0" * 10), "does not match shape"),
        "raw bytes over the shape": (_grpc_request(model, full, raw=b"\0" * (4 * n + 4)), "does not match shape"),
        "too few typed values": (_grpc_request(model, full, contents=[1.0] * 3), "does not match shape"),
        "shared memory": (_grpc_request(model, full, raw=b"\0" * 4 * n, shared_memory=True), "shared memory"),
    }
    stub = service_pb2_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(server["grpc"]))
    for what, (request, want) in cases.items():
        with pytest.raises(grpc.RpcError) as e:
            stub.ModelInfer(request, timeout=60)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (what, e.value.code(), e.value.details())
        assert "local_bev" in e.value.details() and want in e.value.details(), (what, e.value.details())
    good = stub.ModelInfer(_grpc_request(model, full, raw=np.zeros(full, np.float32).tobytes()), timeout=60)
    assert list(good.outputs[0].shape) == [1, *engine.pack(name).entries["adapter"].output.shape[1:]]


# superscripts, Arabic-Indic and full-width digits, a sign, spaces, an underscore (int() takes all of these) and a
# length of more digits than int() converts
@pytest.mark.parametrize(
    "value", ["¹²", "1²³", "١٢", "１２", " 5", "5 ", "+5", "5_0", "9" * 5000, "-1", "0x5", "5.0", ""]
)
def test_split_body_takes_a_header_length_of_ascii_decimal_digits_only(value):
    with pytest.raises(ProtocolError, match=f"{HDR}: .*ASCII decimal digits"):
        split_body(b'{"inputs": []}' + b"\0" * 64, value)
    assert split_body(b'{"inputs": []}\0\0', "014") == ({"inputs": []}, b"\0\0")  # leading zeros are decimal digits


def test_a_header_length_that_is_not_ascii_digits_or_given_twice_is_a_400(server, engine, packs):
    name = packs["main"][0]
    x = _x(engine, name, "adapter", seed=5)
    body, headers = _binary_request(x, "local_bev")
    n = headers[HDR]
    for value in ("¹²", n[:-1] + "³", "9" * 5000):  # latin-1 superscripts reach the server as such
        status, _, data = _raw(server, "POST", f"/v2/models/{name}.adapter/infer", body, {**headers, HDR: value})
        assert status == 400 and "ASCII decimal digits" in json.loads(data)["error"], (value[:8], status, data)
    host, port = server["rest"].split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    try:
        conn.putrequest("POST", f"/v2/models/{name}.adapter/infer")
        for k, v in ((HDR, n), (HDR, "3"), ("Content-Length", str(len(body)))):
            conn.putheader(k, v)
        conn.endheaders(body)
        r = conn.getresponse()
        assert r.status == 400 and "given 2 times" in json.loads(r.read())["error"]
    finally:
        conn.close()
    assert np.array_equal(_http_infer(server, f"{name}.adapter", "adapter", x), engine.run(name, "adapter", x))


def test_every_rest_refusal_is_a_kserve_error_body(server, engine, packs):
    """FastAPI's own answers (no route, a method not allowed, a body it cannot parse) and JSON fields of the wrong
    type are 4xx with ``{"error": ...}`` (what Triton's clients decode), never a 500 or FastAPI's ``{"detail": ...}``."""
    name = packs["main"][0]
    infer, x = f"/v2/models/{name}.adapter/infer", _x(engine, name, "adapter")
    tensor = {"name": "local_bev", "datatype": "FP32", "shape": list(x.shape), "data": x.ravel().tolist()}
    head = lambda **kw: json.dumps({"inputs": [{**tensor, **kw}]}).encode()  # noqa: E731
    as_json = {"Content-Type": "application/json"}
    cases = {
        "no such route": ("GET", "/v2/nope", b"", {}, 404, "Not Found"),
        "method not allowed": ("DELETE", "/v2/health/live", b"", {}, 405, "Method Not Allowed"),
        "JSON not UTF-8": ("POST", infer, b'{"inputs": [{"name": "\xff"}]}', as_json, 400, "parsing the body"),
        "datatype a list": ("POST", infer, (h := head(datatype=["FP32"])), {HDR: str(len(h))}, 400, "not served"),
        "datatype an object": ("POST", infer, (h := head(datatype={})), {HDR: str(len(h))}, 400, "not served"),
        "binary_data not a boolean": (
            "POST",
            infer,
            json.dumps(
                {"inputs": [tensor], "outputs": [{"name": "protocol_bev", "parameters": {"binary_data": "yes"}}]}
            ).encode(),
            as_json,
            400,
            "true or false",
        ),
    }
    for what, (method, path, body, headers, want_status, want_text) in cases.items():
        status, h, data = _raw(server, method, path, body, headers)
        assert status == want_status and h["content-type"] == "application/json", (what, status, data)
        assert want_text in json.loads(data)["error"], (what, data)


def test_triton_client_calls_answer_over_both_protocols(server, engine, packs):
    """What a stock client calls besides inference: health, metadata, readiness, and the model configuration and
    statistics a KServe server does not serve (answered with what to use instead, not a bare 404 or 'Method not
    found')."""
    name = packs["main"][0]
    model = f"{name}.adapter"
    h, g = httpclient.InferenceServerClient(server["rest"]), grpcclient.InferenceServerClient(server["grpc"])
    assert h.is_server_live() and h.is_server_ready() and g.is_server_live() and g.is_server_ready()
    assert h.is_model_ready(model) and g.is_model_ready(model)
    assert not h.is_model_ready("nope.adapter")  # tritonclient.http reads any refusal as not ready
    with pytest.raises(InferenceServerException, match="nope.adapter does not exist") as e:
        g.is_model_ready("nope.adapter")
    assert e.value.status() == "StatusCode.NOT_FOUND"
    assert (
        h.get_model_metadata(model)["inputs"][0]["name"]
        == g.get_model_metadata(model, as_json=True)["inputs"][0]["name"]
    )
    for call, want in (("get_model_config", "model metadata"), ("get_inference_statistics", "/metrics")):
        with pytest.raises(InferenceServerException, match="not served") as e:
            getattr(h, call)(model)
        assert e.value.status() == "501" and want in e.value.message(), e.value.message()
        with pytest.raises(InferenceServerException, match="not served") as e:
            getattr(g, call)(model)
        assert e.value.status() == "StatusCode.UNIMPLEMENTED", e.value.status()
        assert want.replace("model metadata", "ModelMetadata") in e.value.message(), e.value.message()
    with pytest.raises(InferenceServerException, match="Not Found: GET /v2/logging") as e:  # no such route: decoded
        h.get_log_settings()
    assert e.value.status() == "404"


def _index_rows(rows) -> list[tuple[str, str, str]]:
    return sorted(
        (r["name"], r["state"], r["reason"]) if isinstance(r, dict) else (r.name, r.state, r.reason) for r in rows
    )


def test_grpc_repository_index_answers_a_stock_client_as_rest_does(server, packs):
    h, g = httpclient.InferenceServerClient(server["rest"]), grpcclient.InferenceServerClient(server["grpc"])
    rows = _index_rows(h.get_model_repository_index())
    assert rows == _index_rows(g.get_model_repository_index().models)
    assert {r[0] for r in rows} == {f"{name}.{role}" for name, _ in packs.values() for role in SERVED_ROLES}
    stub = service_pb2_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(server["grpc"]))
    ready = stub.RepositoryIndex(service_pb2.RepositoryIndexRequest(ready=True), timeout=60)
    assert _index_rows(ready.models) == rows  # every model is ready here
    with pytest.raises(grpc.RpcError) as e:
        stub.RepositoryIndex(service_pb2.RepositoryIndexRequest(repository_name="elsewhere"), timeout=60)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "one unnamed repository" in e.value.details()


def test_grpc_load_and_unload_take_a_stock_clients_model_name(packs, engine):
    """tritonclient.grpc puts the model name in field 2 of the load and unload requests (KServe's proto: field 1)."""
    name, path = packs["other"]
    proc, rest, grpc_address = _start(str(packs["main"][1]), str(path))
    server = {"rest": rest, "grpc": grpc_address}
    try:
        h, g = httpclient.InferenceServerClient(rest), grpcclient.InferenceServerClient(grpc_address)
        g.unload_model(f"{name}.reverter")  # a model name unloads its whole pack
        rows = _index_rows(g.get_model_repository_index().models)
        assert rows == _index_rows(h.get_model_repository_index())
        states = {r[0]: r[1] for r in rows}
        assert states[f"{name}.adapter"] == states[f"{name}.reverter"] == "NotReady"
        assert states[f"{packs['main'][0]}.adapter"] == "Ready"
        stub = service_pb2_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(grpc_address))
        ready = stub.RepositoryIndex(service_pb2.RepositoryIndexRequest(ready=True), timeout=60)
        assert {m.name for m in ready.models} == {f"{packs['main'][0]}.{role}" for role in SERVED_ROLES}
        assert not g.is_model_ready(f"{name}.adapter")
        with pytest.raises(InferenceServerException, match="never-seen does not exist") as e:
            g.load_model("never-seen")
        assert e.value.status() == "StatusCode.NOT_FOUND"
        with pytest.raises(InferenceServerException, match="parameters config are not supported") as e:
            g.load_model(name, config="{}")
        assert e.value.status() == "StatusCode.INVALID_ARGUMENT"
        g.load_model(name)
        assert g.is_model_ready(f"{name}.adapter") and h.is_model_ready(f"{name}.reverter")
        x = _x(engine, name, "adapter")
        assert np.array_equal(_grpc_infer(server, f"{name}.adapter", "adapter", x), engine.run(name, "adapter", x))
    finally:
        _stop(proc)


def test_16_concurrent_requests_get_their_own_results(server, engine, packs):
    jobs = []
    for t in range(16):
        name = packs["main" if t % 2 else "other"][0]
        role = SERVED_ROLES[(t // 2) % 2]
        x = _x(engine, name, role, batch=1 + t % 3 // 2, seed=100 + t)
        jobs.append((_grpc_infer if t % 4 < 2 else _http_infer, name, role, x, engine.run(name, role, x)))
    failures, barrier = [], threading.Barrier(len(jobs))

    def work(infer, name, role, x, want):
        try:
            barrier.wait(60)
            for _ in range(2):
                if not np.array_equal(infer(server, f"{name}.{role}", role, x), want):
                    failures.append((infer.__name__, name, role))
        except Exception as exc:  # noqa: BLE001 (reported below)
            failures.append(repr(exc))

    threads = [threading.Thread(target=work, args=job) for job in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(300)
    assert not any(th.is_alive() for th in threads) and not failures, failures


def _predict_counts(server) -> dict[str, float]:
    """``request_predict_seconds_count`` per model from a Prometheus scrape of /metrics."""
    with urllib.request.urlopen(f"http://{server['rest']}/metrics", timeout=30) as r:
        text = r.read().decode()
    counts = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "request_predict_seconds_count":
                counts[sample.labels["model_name"]] = sample.value
    return counts


def test_prometheus_scrape_lists_inference_counts(server, engine, packs):
    name = packs["other"][0]
    model = f"{name}.reverter"
    before = _predict_counts(server).get(model, 0.0)
    x = _x(engine, name, "reverter", seed=7)
    for _ in range(3):
        _http_infer(server, model, "reverter", x)
    _grpc_infer(server, model, "reverter", x)
    assert _predict_counts(server)[model] == before + 4


def test_repository_unload_load_and_the_body_limit(packs, engine):
    name, path = packs["other"]
    proc, rest, grpc = _start(str(packs["main"][1]), str(path), "--max-body-mib", "1")
    server = {"rest": rest, "grpc": grpc}
    try:
        h = httpclient.InferenceServerClient(rest)
        x = _x(engine, name, "adapter")
        h.unload_model(f"{name}.reverter")  # a model name unloads its whole pack
        states = {m["name"]: m["state"] for m in h.get_model_repository_index()}
        assert states[f"{name}.adapter"] == states[f"{name}.reverter"] == "NotReady"
        assert states[f"{packs['main'][0]}.adapter"] == "Ready"
        assert not h.is_model_ready(f"{name}.adapter")
        with pytest.raises(InferenceServerException, match="not ready") as e:
            _http_infer(server, f"{name}.adapter", "adapter", x)
        assert e.value.status() == "503"
        with pytest.raises(InferenceServerException) as e:
            _grpc_infer(server, f"{name}.adapter", "adapter", x)
        assert e.value.status() == "StatusCode.UNAVAILABLE"
        with pytest.raises(InferenceServerException, match="does not exist") as e:
            h.load_model("never-seen")
        assert e.value.status() == "404"
        h.load_model(name)
        assert h.is_model_ready(f"{name}.adapter") and h.is_model_ready(f"{name}.reverter")
        assert np.array_equal(_grpc_infer(server, f"{name}.adapter", "adapter", x), engine.run(name, "adapter", x))
        big = _x(engine, name, "reverter")  # 1 MiB of tensor and its JSON header: over the limit
        body, headers = _binary_request(big, "protocol_bev")
        status, data = _announce(server, f"/v2/models/{name}.reverter/infer", len(body), headers)
        assert status == 413 and "limit" in json.loads(data)["error"]
        assert h.is_server_live()
    finally:
        _stop(proc)


def test_cli_refuses_a_broken_pack_with_exit_status_2(tmp_path):
    app = typer.Typer()
    app.command()(serve)
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(app, [str(tmp_path / "empty"), "--port", "0"])
    assert r.exit_code == 2 and "manifest.json" in r.output and "Traceback" not in r.output


def test_bench_serve_drives_both_protocols_from_a_second_process(packs):
    """`stamp bench serve`: REST and gRPC at 1 and 2 clients against one server process, no errors, memory flat."""
    from stamp_deploy.runtime.loadtest import serve_bench

    r = serve_bench(packs["main"][1], clients=(1, 2), seconds=2.0, runs=5)
    assert [(run["protocol"], run["clients"]) for run in r["runs"]] == [
        ("http", 1),
        ("http", 2),
        ("grpc", 1),
        ("grpc", 2),
    ]
    for run in r["runs"]:
        assert run["errors"] == 0, run["first_errors"]
        assert run["requests"] >= 1 and run["latency_ms"]["p50"] <= run["latency_ms"]["p99"]
        assert run["server_rss_mib"]["second_half_max"] <= run["server_rss_mib"]["first_half_max"] + 32
    assert set(r["round_trip"]) == {"http", "grpc"} and r["in_process_ms"] > 0
    for t in r["round_trip"].values():
        assert t["over_in_process"] == pytest.approx(t["p50_ms"] / r["in_process_ms"], rel=0.01)
