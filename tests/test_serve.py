"""The KServe v2 / Triton HTTP server on real packs, driven by a stock tritonclient and by raw HTTP."""

import gzip
import http.client
import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import tritonclient.http as httpclient
import typer
from tritonclient.utils import InferenceServerException
from typer.testing import CliRunner

from stamp_cli.serve import serve
from stamp_deploy.export.exporter import export_pack
from stamp_deploy.runtime.engine import Engine
from stamp_deploy.runtime.server import StampServer

A4 = "agent4-lidar-pillars-pyramid-dynamic"
HDR = "Inference-Header-Content-Length"


@pytest.fixture(scope="module")
def packs(tiny_zoo, tiny_fit, tmp_path_factory):
    base = tmp_path_factory.mktemp("serve")
    kw = {"root": tiny_zoo["root"], "zoo": tiny_zoo["zoo"]}
    main = export_pack(tiny_fit, base / "p-main", **kw)
    other = export_pack(tiny_fit, base / "p-other", name="other--a4", group="other", **kw)
    return {"main": (main.name, base / "p-main"), "other": (other.name, base / "p-other")}


def _engine(packs) -> Engine:
    engine = Engine(threads=1)
    for _, path in packs.values():
        engine.load(path)
    return engine


@pytest.fixture(scope="module")
def engine(packs):
    return _engine(packs)


@pytest.fixture(scope="module")
def server(engine):
    with StampServer(engine, port=0) as s:
        yield s


def _client(server) -> httpclient.InferenceServerClient:
    return httpclient.InferenceServerClient(f"127.0.0.1:{server.port}")


def _x(engine, pack, role, batch=1, seed=0) -> np.ndarray:
    shape = engine.pack(pack).entries[role].input.shape[1:]
    return np.random.default_rng(seed).standard_normal((batch, *shape), dtype=np.float32)


def _infer(client, pack, role, x, binary_in=True, binary_out=True, outputs="ask", **kw):
    entry_in, entry_out = ("local_bev", "protocol_bev") if role == "adapter" else ("protocol_bev", "local_bev")
    inp = httpclient.InferInput(entry_in, list(x.shape), "FP32")
    inp.set_data_from_numpy(x, binary_data=binary_in)
    outs = [httpclient.InferRequestedOutput(entry_out, binary_data=binary_out)] if outputs == "ask" else None
    result = client.infer(f"{pack}.{role}", [inp], outputs=outs, **kw)
    return result, result.as_numpy(entry_out)


def _raw(server, method, path, body=b"", headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        data = r.read()
        return r.status, dict(r.getheaders()), data
    finally:
        conn.close()


def _binary_request(x, name, datatype="FP32", shape=None, size=None, extra=b"", **request):
    raw = x.tobytes()
    head = json.dumps({"inputs": [{"name": name, "datatype": datatype, "shape": shape or list(x.shape),
                                   "parameters": {"binary_data_size": len(raw) if size is None else size}}],
                       **request}).encode()
    return head + raw + extra, {HDR: str(len(head)), "Content-Type": "application/octet-stream"}


def test_server_module_does_not_import_torch():
    code = "import sys, stamp_deploy.runtime.server; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_protocol_layer_has_no_transport():
    """oip.py decides what requests mean; sockets and http.server belong to server.py only."""
    import ast

    from stamp_deploy.runtime import oip

    tree = ast.parse(open(oip.__file__, encoding="utf-8").read())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    transport = {m for m in imported if m.split(".")[0] in ("http", "socket", "socketserver", "urllib")}
    assert not transport, transport
    code = "import sys, stamp_deploy.runtime.oip; print(sorted(m for m in ('http.server', 'socketserver') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_health_and_metadata_match_the_manifests(server, engine, packs):
    client = _client(server)
    assert client.is_server_live() and client.is_server_ready()
    meta = client.get_server_metadata()
    assert meta["name"] == "stamp" and {"binary_tensor_data", "model_repository"} <= set(meta["extensions"])
    for name, _ in packs.values():
        for role in ("adapter", "reverter"):
            model = f"{name}.{role}"
            entry = engine.pack(name).entries[role]
            assert client.is_model_ready(model) and client.is_model_ready(model, "1")
            md = client.get_model_metadata(model)
            assert md == client.get_model_metadata(model, "1")
            assert md["name"] == model and md["versions"] == ["1"] and md["platform"] == "onnxruntime_onnx"
            assert md["inputs"] == [{"name": entry.input.name, "datatype": "FP32", "shape": entry.input.shape}]
            assert md["outputs"] == [{"name": entry.output.name, "datatype": "FP32", "shape": entry.output.shape}]
            assert entry.input.shape[0] == -1
            cfg = client.get_model_config(model)
            assert cfg["max_batch_size"] == 8 and cfg["input"][0]["dims"] == entry.input.shape[1:]
            assert cfg["output"][0]["data_type"] == "TYPE_FP32"
    assert not client.is_model_ready("nope.adapter") and not client.is_model_ready(f"{name}.adapter", "2")
    with pytest.raises(InferenceServerException, match="unknown model") as e:
        client.get_model_metadata("nope.adapter")
    assert e.value.status() == "404"
    status, headers, body = _raw(server, "GET", "/v2/health/live")
    assert (status, body, headers["Content-Length"]) == (200, b"", "0")


@pytest.mark.parametrize("role", ["adapter", "reverter"])
def test_infer_binary_and_json_equal_the_engine(server, engine, packs, role):
    client = _client(server)
    for key in ("main", "other"):
        name = packs[key][0]
        for batch in (1, 2):
            x = _x(engine, name, role, batch, seed=batch)
            want = engine.run(name, role, x)
            assert want.shape[0] == batch
            for binary_in in (True, False):
                for binary_out in (True, False):
                    result, got = _infer(client, name, role, x, binary_in, binary_out, request_id="r-7")
                    assert got.dtype == np.float32 and np.array_equal(got, want), (key, batch, binary_in, binary_out)
                    out = result.get_response()["outputs"][0]
                    assert ("data" in out) is not binary_out and out["shape"] == list(want.shape)
                    assert result.get_response()["id"] == "r-7" and result.get_response()["model_version"] == "1"
            _, got = _infer(client, name, role, x, outputs=None, model_version="1")  # default: binary_data_output
            assert np.array_equal(got, want)


def test_gzip_request_body_and_plain_json(server, engine, packs):
    name = packs["main"][0]
    x = _x(engine, name, "reverter", seed=5)
    body, headers = _binary_request(x, "protocol_bev", parameters={"binary_data_output": True})
    status, h, data = _raw(server, "POST", f"/v2/models/{name}.reverter/infer", gzip.compress(body),
                           {**headers, "Content-Encoding": "gzip"})
    assert status == 200 and h["Content-Type"] == "application/octet-stream"
    n = int(h[HDR])
    head = json.loads(data[:n])
    out = head["outputs"][0]
    got = np.frombuffer(data[n:], "<f4").reshape(out["shape"])
    assert out["parameters"]["binary_data_size"] == len(data) - n and np.array_equal(got, engine.run(name, "reverter", x))
    req = {"inputs": [{"name": "protocol_bev", "datatype": "FP32", "shape": list(x.shape), "data": x.tolist()}]}  # nested
    status, h, data = _raw(server, "POST", f"/v2/models/{name}.reverter/infer", json.dumps(req).encode())
    assert status == 200 and h["Content-Type"] == "application/json" and HDR not in h
    out = json.loads(data)["outputs"][0]
    assert np.array_equal(np.array(out["data"], np.float32).reshape(out["shape"]), engine.run(name, "reverter", x))


def test_repository_unload_and_load_round_trip(packs):
    engine = _engine(packs)
    name = packs["other"][0]
    x = _x(engine, name, "adapter")
    want = engine.run(name, "adapter", x)
    with StampServer(engine, port=0) as server:
        client = _client(server)
        index = client.get_model_repository_index()
        assert len(index) == 4 and all(m["state"] == "READY" and m["version"] == "1" for m in index)
        client.unload_model(f"{name}.reverter")  # a model name unloads its whole pack
        assert name not in engine.packs
        states = {m["name"]: m["state"] for m in client.get_model_repository_index()}
        assert states[f"{name}.adapter"] == states[f"{name}.reverter"] == "UNAVAILABLE"
        assert states[f"{packs['main'][0]}.adapter"] == "READY"
        status, _, body = _raw(server, "POST", "/v2/repository/index", b'{"ready": true}')
        assert status == 200 and len(json.loads(body)) == 2
        assert not client.is_model_ready(f"{name}.adapter")
        with pytest.raises(InferenceServerException, match="not loaded") as e:
            _infer(client, name, "adapter", x)
        assert e.value.status() == "400"
        client.unload_model(name)  # already unloaded: fine
        with pytest.raises(InferenceServerException, match="unknown model or pack") as e:
            client.load_model("never-seen")
        assert e.value.status() == "400"
        client.load_model(name)
        assert client.is_model_ready(f"{name}.adapter") and name in engine.packs
        _, got = _infer(client, name, "adapter", x)
        assert np.array_equal(got, want)
        assert all(m["state"] == "READY" for m in client.get_model_repository_index())


def test_bad_requests_get_4xx_json_errors_and_the_server_keeps_serving(server, engine, packs):
    name = packs["main"][0]
    path = f"/v2/models/{name}.adapter/infer"
    x = _x(engine, name, "adapter")
    nan = x.copy()
    nan[0, 3, 4, 5] = np.nan
    good, good_h = _binary_request(x, "local_bev")
    json_nan = json.dumps({"inputs": [{"name": "local_bev", "datatype": "FP32", "shape": list(x.shape),
                                       "data": [float("nan")] + [0.0] * (x.size - 1)}]}).encode()
    cases = {
        "wrong shape": (path, *_binary_request(x[:, :, :16], "local_bev"), 400, "shape"),
        "wrong datatype": (path, *_binary_request(x.astype(np.float64), "local_bev", "FP64"), 400, "datatype FP32"),
        "fp16 bytes labelled FP16": (path, *_binary_request(x.astype(np.float16), "local_bev", "FP16"), 400, "datatype"),
        "batch over the limit": (path, *_binary_request(np.zeros((9, 96, 32, 32), np.float32), "local_bev"), 400, "shape"),
        "NaN (binary)": (path, *_binary_request(nan, "local_bev"), 400, "NaN"),
        "NaN (JSON)": (path, json_nan, {}, 400, "NaN"),
        "unknown model": (f"/v2/models/{name}.nope/infer", good, good_h, 404, "unknown model"),
        "unknown version": (f"/v2/models/{name}.adapter/versions/3/infer", good, good_h, 404, "version"),
        "unknown input": (path, *_binary_request(x, "protocol_bev"), 400, "unexpected input"),
        "missing input": (path, b'{"inputs": []}', {}, 400, "missing input"),
        "unknown output": (path, json.dumps({"inputs": [], "outputs": [{"name": "x"}]}).encode(), {}, 400, "unknown output"),
        "malformed JSON": (path, b'{"inputs": [', {}, 400, "malformed"),
        "JSON not an object": (path, b"[1, 2]", {}, 400, "JSON object"),
        "strings as data": (path, json.dumps({"inputs": [{"name": "local_bev", "datatype": "FP32", "shape": list(x.shape),
                                                          "data": ["1.0"] * x.size}]}).encode(), {}, 400, "numbers"),
        "too few values": (path, json.dumps({"inputs": [{"name": "local_bev", "datatype": "FP32", "shape": list(x.shape),
                                                        "data": [1.0, 2.0]}]}).encode(), {}, 400, "values"),
        "binary size larger than the body": (path, *_binary_request(x, "local_bev", size=x.nbytes + 4), 400, "add up"),
        "extra bytes after the tensor": (path, *_binary_request(x, "local_bev", extra=b"\0" * 8), 400, "add up"),
        "binary size not the shape's": (path, *_binary_request(x[:, :95], "local_bev", shape=list(x.shape)), 400,
                                        "does not match"),
        "binary size without the header": (path, good[int(good_h[HDR]):], {}, 400, "malformed"),
        "header length over the body": (path, good, {HDR: str(len(good) + 1)}, 400, HDR),
        "header length not a number": (path, good, {HDR: "12abc"}, 400, HDR),
        "binary size but no header": (path, good[:int(good_h[HDR])], {}, 400, "no Inference-Header"),
        "bad gzip": (path, b"not gzip", {"Content-Encoding": "gzip"}, 400, "gzip"),
        "unknown encoding": (path, good, {**good_h, "Content-Encoding": "br"}, 415, "Content-Encoding"),
        "unknown endpoint": ("/v2/nothing/here", b"", {}, 404, "unknown endpoint"),
        "not v2": ("/v1/models", b"", {}, 404, "unknown endpoint"),
        "load override config": (f"/v2/repository/models/{name}/load", b'{"parameters": {"config": "{}"}}', {}, 400,
                                 "not supported"),
        "unload unknown": ("/v2/repository/models/nope/unload", b"", {}, 400, "unknown model or pack"),
    }
    for what, (target, body, headers, want_status, want_text) in cases.items():
        status, h, data = _raw(server, "POST", target, body, headers)
        assert status == want_status, (what, status, data)
        assert h["Content-Type"] == "application/json" and int(h["Content-Length"]) == len(data), what
        err = json.loads(data)["error"]
        assert isinstance(err, str) and want_text in err, (what, err)
    for target, want_status in ((f"/v2/models/{name}.adapter/infer", 405), ("/v2/repository/index", 405)):
        status, _, data = _raw(server, "GET", target)
        assert status == want_status and "error" in json.loads(data)
    status, _, data = _raw(server, "FROB", "/v2")
    assert status == 501 and "error" in json.loads(data)

    # a keep-alive connection survives a refused request, and the server still answers everyone
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    conn.request("POST", path, body=b"{", headers={})
    r = conn.getresponse()
    assert r.status == 400 and "error" in json.loads(r.read())
    conn.request("POST", path, body=good, headers=good_h)
    r = conn.getresponse()
    assert r.status == 200 and r.read()
    conn.close()
    _, got = _infer(_client(server), name, "adapter", x)
    assert np.array_equal(got, engine.run(name, "adapter", x))


def test_body_over_the_limit_is_413_before_reading(engine, packs):
    name = packs["main"][0]
    x = _x(engine, name, "adapter")  # 393 KiB of input
    with StampServer(engine, port=0, max_body_bytes=64 << 10) as server:
        body, headers = _binary_request(x, "local_bev")
        status, h, data = _raw(server, "POST", f"/v2/models/{name}.adapter/infer", body, headers)
        assert status == 413 and "limit" in json.loads(data)["error"] and h.get("Connection") == "close"
        # a body announced as larger than the limit is refused without waiting for it
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        conn.putrequest("POST", f"/v2/models/{name}.adapter/infer")
        conn.putheader("Content-Length", str(1 << 30))
        conn.endheaders()
        r = conn.getresponse()
        assert r.status == 413 and "error" in json.loads(r.read())
        conn.close()
        bomb = gzip.compress(b" " * (1 << 20))
        status, _, data = _raw(server, "POST", "/v2/repository/index", bomb, {"Content-Encoding": "gzip"})
        assert status == 413 and "decompressed" in json.loads(data)["error"]
        client = _client(server)
        with pytest.raises(InferenceServerException) as e:
            _infer(client, name, "adapter", x)
        assert e.value.status() == "413"
        assert client.is_server_live()
        assert _raw(server, "GET", f"/v2/models/{name}.adapter/ready")[0] == 200


def test_concurrent_tritonclient_users_get_their_own_results(server, engine, packs):
    jobs = []
    for t in range(8):
        name = packs["main" if t % 2 else "other"][0]
        role = "adapter" if t % 4 < 2 else "reverter"
        x = _x(engine, name, role, batch=1 + t % 2, seed=100 + t)
        jobs.append((name, role, x, engine.run(name, role, x)))
    failures, barrier = [], threading.Barrier(len(jobs))

    def work(name, role, x, want):
        try:
            client = _client(server)
            barrier.wait()
            for i in range(10):
                _, got = _infer(client, name, role, x, binary_in=True, binary_out=i % 3 != 0)
                if not np.array_equal(got, want):
                    failures.append((name, role, i))
            client.close()
        except Exception as exc:  # noqa: BLE001 (reported below)
            failures.append(repr(exc))

    threads = [threading.Thread(target=work, args=job) for job in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    assert not any(th.is_alive() for th in threads) and not failures, failures


def test_cli_refuses_a_broken_pack_with_exit_status_2(tmp_path):
    app = typer.Typer()
    app.command()(serve)
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(app, [str(tmp_path / "empty"), "--port", "0"])
    assert r.exit_code == 2 and "manifest.json" in r.output and "Traceback" not in r.output


def test_load_test_from_a_second_process(packs):
    """`stamp serve` in its own process, concurrent tritonclient clients from this one: no errors, memory flat."""
    from stamp_deploy.runtime.loadtest import load_test

    r = load_test(packs["main"][1], clients=3, seconds=3.0)
    assert r["errors"] == 0, r["first_errors"]
    assert r["requests"] >= 3 and r["latency_ms"]["p50"] <= r["latency_ms"]["p99"]
    assert r["server_rss_mib"]["second_half_max"] <= r["server_rss_mib"]["first_half_max"] + 16
