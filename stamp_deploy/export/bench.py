"""``stamp bench pack``: pack size at the paper's shapes (sizes are exact, not timed)."""

from __future__ import annotations

import torch

from ..cfa.translator import AdapterReverterPair
from ..spec import FeatureSpec
from .onnx_graph import count_parameters, export_module, fp16_weights
from .optimize import optimize_graph

__all__ = ["PAPER_LOCAL", "PAPER_PROTOCOL", "pack_size", "op_profile", "conv_flops", "matmul_gflops", "runtime_bench"]

PAPER_LOCAL = FeatureSpec.square(256, 64, 51.2)  # the paper's agent-1 feature (OPV2V range)
PAPER_PROTOCOL = FeatureSpec.square(64, 128, 51.2)
MIB = 1 << 20


def pack_size(
    local: FeatureSpec = PAPER_LOCAL,
    protocol: FeatureSpec = PAPER_PROTOCOL,
    hidden: int = 64,
    blocks: int = 3,
    kind: str = "convnext",
) -> dict:
    """Bytes of the adapter and reverter ONNX files (fp32 and fp16-weight twins) for a pair at these shapes."""
    torch.manual_seed(0)
    pair = AdapterReverterPair(local, protocol, hidden=hidden, blocks=blocks, kind=kind).eval()
    out = {
        "local": local.to_dict(),
        "protocol": protocol.to_dict(),
        "hidden": hidden,
        "blocks": blocks,
        "kind": kind,
        "pair_parameters": pair.num_parameters(),
        "models": {},
    }
    for role, module, spec in (("adapter", pair.adapter, local), ("reverter", pair.reverter, protocol)):
        g = optimize_graph(export_module(module, torch.randn(2, spec.channels, spec.height, spec.width), "in", "out"))
        g16 = fp16_weights(g)
        out["models"][role] = {
            "fp32_bytes": len(g.SerializeToString()),
            "fp16_bytes": len(g16.SerializeToString()),
            "stored_parameters": count_parameters(g),
            "torch_parameters": sum(p.numel() for p in module.parameters()),
        }
    fp32 = sum(m["fp32_bytes"] for m in out["models"].values())
    fp16 = sum(m["fp16_bytes"] for m in out["models"].values())
    out["total"] = {
        "fp32_bytes": fp32,
        "fp16_bytes": fp16,
        "fp32_MiB": fp32 / MIB,
        "fp16_MiB": fp16 / MIB,
        "fp32_over_raw_weights": fp32 / (4 * pair.num_parameters()["total"]),
        "fp16_over_fp32": fp16 / fp32,
    }
    return out


def _median_ms(fn, runs: int, warmup: int = 2) -> float:
    import time

    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(sorted(ts)[len(ts) // 2] * 1e3)


def conv_flops(module: torch.nn.Module, x: torch.Tensor) -> int:
    """2 x multiply-accumulates of every Conv2d and ConvTranspose2d for input ``x`` (the dominant cost; norms and
    GELU not counted): a convolution's per output element, a transposed one's per input element."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        k = m.kernel_size[0] * m.kernel_size[1]
        if isinstance(m, torch.nn.ConvTranspose2d):
            total += 2 * inp[0].numel() * (m.out_channels // m.groups) * k
        else:
            total += 2 * out.numel() * (m.in_channels // m.groups) * k

    convs = (torch.nn.Conv2d, torch.nn.ConvTranspose2d)
    handles = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, convs)]
    with torch.no_grad():
        module(x)
    for h in handles:
        h.remove()
    return total


def matmul_gflops(threads: int, n: int = 1536, runs: int = 5) -> float:
    """fp32 matrix-product rate of this machine, measured now (torch/MKL, ``threads`` threads)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = _median_ms(lambda: torch.mm(a, b), runs)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def _rss_mib() -> float:
    from ..runtime.loadtest import rss_kib

    kib = rss_kib()
    return kib / 1024 if kib is not None else float("nan")


def _pack_copies(pack_dir, out_dir, n: int) -> list:
    """``n`` copies of a pack, each its own name and group (the manifest is not in its own file list)."""
    import json
    import shutil
    from pathlib import Path

    out = []
    for i in range(n):
        dst = Path(out_dir) / f"copy{i:02d}"
        shutil.copytree(pack_dir, dst)
        (dst / "pack.sig").unlink(missing_ok=True)
        shutil.rmtree(dst / "triton", ignore_errors=True)
        m = json.loads((dst / "manifest.json").read_text())
        m["name"], m["group"] = f"bench{i:02d}", f"g{i:02d}"
        m["files"] = {k: v for k, v in m["files"].items() if not k.startswith("triton/")}
        (dst / "manifest.json").write_text(json.dumps(m))
        out.append(dst)
    return out


def op_profile(model: bytes, x, runs: int = 5) -> dict:
    """Where a model's time goes: onnxruntime's profiler over ``runs`` runs on ``x``, per operator type of the
    optimised graph (after onnxruntime's fusions and layout changes), ``{op: {"ms": per run, "share": of all}}``,
    largest first."""
    import json
    import tempfile
    from pathlib import Path

    from ..runtime.sessions import new_session

    with tempfile.TemporaryDirectory() as tmp:
        sess = new_session(model, profile=str(Path(tmp) / "profile"))
        for _ in range(runs + 1):
            sess.run(None, {sess.get_inputs()[0].name: x})
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + e["dur"] / 1e3 / (runs + 1)
    total = sum(per_op.values()) or 1.0
    return {
        op: {"ms": round(ms, 2), "share": round(ms / total, 4)}
        for op, ms in sorted(per_op.items(), key=lambda kv: -kv[1])
    }


def _model_latency(module: torch.nn.Module, spec: FeatureSpec, rate: float, runs: int) -> dict:
    """One model at batch 1: torch eager, onnxruntime fp32 and fp16-weight latency, against the compute floor at ``rate``."""
    from ..runtime.sessions import new_session

    x = torch.randn(1, spec.channels, spec.height, spec.width)
    exported = export_module(module, x, "in", "out")
    g = optimize_graph(exported)  # what a pack ships
    s0, s32 = new_session(exported.SerializeToString()), new_session(g.SerializeToString())
    s16 = new_session(fp16_weights(g).SerializeToString())
    xn = x.numpy()
    flops = conv_flops(module, x)
    floor_ms = flops / (rate * 1e9) * 1e3
    with torch.inference_mode():
        eager = _median_ms(lambda: module(x), runs)
    ort0 = _median_ms(lambda: s0.run(None, {"in": xn}), runs)
    ort32 = _median_ms(lambda: s32.run(None, {"in": xn}), runs)
    ort16 = _median_ms(lambda: s16.run(None, {"in": xn}), runs)
    return {
        "input": list(x.shape),
        "gflop": round(flops / 1e9, 3),
        "floor_ms": round(floor_ms, 2),
        "torch_eager_ms": round(eager, 2),
        "onnxruntime_exported_ms": round(ort0, 2),
        "onnxruntime_fp32_ms": round(ort32, 2),
        "onnxruntime_fp16_weights_ms": round(ort16, 2),
        "exported_over_floor": round(ort0 / floor_ms, 2),
        "onnxruntime_over_floor": round(ort32 / floor_ms, 2),
        "optimized_over_exported": round(ort32 / ort0, 3),
        "torch_over_onnxruntime": round(eager / ort32, 2),
        "fp16_over_fp32": round(ort16 / ort32, 2),
        "profile": op_profile(g.SerializeToString(), xn),
    }


def _http_ms(engine, entry, x, runs: int) -> float | None:
    """Median KServe v2 REST round trip of ``bench00.adapter`` through ``stamp serve``'s server (KServe's ModelServer,
    in this process; None without the serve extra or tritonclient). gRPC is measured by ``stamp bench serve``: a
    gRPC client cannot share a process with KServe (docs/formats/serving.md)."""
    try:
        import tritonclient.http as http

        from ..serve import StampServer
    except ImportError:
        return None
    with StampServer(engine, http_port=0, grpc_port=None) as server:
        c = http.InferenceServerClient(url=server.url.split("://", 1)[1])
        inp = http.InferInput(entry.input.name, list(x.shape), "FP32")
        inp.set_data_from_numpy(x, binary_data=True)
        req = [http.InferRequestedOutput(entry.output.name, binary_data=True)]
        return _median_ms(lambda: c.infer("bench00.adapter", [inp], outputs=req), runs)


def _packs_bench(pack_dir, threads: int, runs: int, packs: int) -> dict:
    """``packs`` copies of the pack in one engine: memory per loaded pack, load time, in-process and HTTP latency."""
    import tempfile
    import time

    import numpy as np

    from ..runtime.engine import Engine

    with tempfile.TemporaryDirectory() as tmp:
        copies = _pack_copies(pack_dir, tmp, packs)
        engine = Engine(threads=threads)
        rss0 = _rss_mib()
        t = time.perf_counter()
        engine.load(copies[0])
        rss1 = _rss_mib()
        for c in copies[1:]:
            engine.load(c)
        load_s = time.perf_counter() - t
        rss_n = _rss_mib()
        first = engine.pack("bench00")
        entry = first.entries["adapter"]
        x = np.random.default_rng(0).standard_normal((1, *entry.input.shape[1:]), dtype=np.float32)
        for name in engine.packs:  # first runs allocate arenas: count them in the resident memory too
            engine.run(name, "adapter", x)
            engine.run(name, "reverter", np.zeros((1, *first.entries["reverter"].input.shape[1:]), np.float32))
        rss_run = _rss_mib()
        inproc = _median_ms(lambda: engine.run("bench00", "adapter", x), runs)
        http_ms = _http_ms(engine, entry, x, runs)
        return {
            "pack": str(pack_dir),
            "loaded": packs,
            "shapes": {"adapter": entry.input.shape, "reverter": first.entries["reverter"].input.shape},
            "load_s_total": round(load_s, 2),
            "load_ms_per_pack": round(load_s / packs * 1e3, 1),
            "rss_mib": {
                "before": round(rss0, 1),
                "one_pack": round(rss1, 1),
                "all_loaded": round(rss_n, 1),
                "after_running_all": round(rss_run, 1),
            },
            "rss_mib_per_additional_pack_loaded": round((rss_n - rss1) / (packs - 1), 2),
            "rss_mib_per_additional_pack_after_runs": round((rss_run - rss1) / (packs - 1), 2),
            "in_process_ms": round(inproc, 2),
            "http_round_trip_ms": None if http_ms is None else round(http_ms, 2),
            "http_over_in_process": None if http_ms is None else round(http_ms / inproc, 2),
        }


def runtime_bench(pack_dir=None, threads: int = 2, runs: int = 10, packs: int = 32) -> dict:
    """Latency of adapter/reverter at the paper's shapes in onnxruntime vs torch eager, against the
    compute floor measured in the same run; with a pack: memory per loaded pack, load time, HTTP round trip."""
    from ..runtime.sessions import use_global_pool

    use_global_pool(threads)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    pair = AdapterReverterPair(PAPER_LOCAL, PAPER_PROTOCOL).eval()
    rate = matmul_gflops(threads)
    out: dict = {"threads": threads, "runs": runs, "matmul_gflops_fp32": round(rate, 1), "models": {}}
    for role, module, spec in (("adapter", pair.adapter, PAPER_LOCAL), ("reverter", pair.reverter, PAPER_PROTOCOL)):
        out["models"][role] = _model_latency(module, spec, rate, runs)
    if pack_dir is not None:
        out["packs"] = _packs_bench(pack_dir, threads, runs, packs)
    return out
