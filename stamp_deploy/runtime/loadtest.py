"""Load test of ``stamp serve`` from a second process on loopback, over REST and gRPC (no torch, no KServe).

The server runs as its own process (``stamp serve PACK --port 0 --grpc-port 0``);
this process drives concurrent stock ``tritonclient.http`` or
``tritonclient.grpc`` clients for a bounded time, checks every answer against
the pack's golden output, and samples the server's resident memory
(``/proc/PID/status``) while they run. :func:`serve_bench` runs every protocol
and client count against one server and sets the round trip next to the
in-process ``Engine.run`` call (docs/formats/serving.md, section Measured).
The client must be another process than a KServe server: kserve and
``tritonclient.grpc`` cannot be imported into one Python process.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..pack.io import FP32_ATOL, dtype
from ..pack.manifest import load_manifest

__all__ = ["PROTOCOLS", "ROUND_TRIP_GOAL", "load_test", "rss_kib", "serve_bench"]

PROTOCOLS = ("http", "grpc")
ROUND_TRIP_GOAL = (1.25, 2.0)  # a served call at most 1.25x the in-process call plus 2 ms (p50, one client)
_ADDRESSES = re.compile(r"at http://([\w.:\[\]-]+:\d+) \(REST\) and ([\w.:\[\]-]+:\d+) \(gRPC\)")


def rss_kib(pid: int | None = None) -> int | None:
    """Resident memory of a process (default: this one) in KiB, from /proc; None where unavailable."""
    pid = os.getpid() if pid is None else pid
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.M)
    return int(m.group(1)) if m else None


def _start_server(pack_dir: Path, threads: int) -> tuple[subprocess.Popen, dict[str, str]]:
    """``stamp serve`` on free ports; returns the process and {"http": host:port, "grpc": host:port}."""
    stamp = Path(sys.executable).with_name("stamp")
    cmd = [str(stamp), "serve", str(pack_dir), "--port", "0", "--grpc-port", "0", "--threads", str(threads)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "COLUMNS": "400"}
    )
    deadline, lines = time.time() + 120, []
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = _ADDRESSES.search(line)
        if m:
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep the pipe drained
            return proc, {"http": m.group(1), "grpc": m.group(2)}
    proc.kill()
    raise RuntimeError(f"stamp serve did not start: {''.join(lines)[-2000:]}")


def _stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()


def _infer_fn(protocol: str, address: str, model: str, entry, x: np.ndarray) -> Callable[[], np.ndarray]:
    """One stock tritonclient of ``protocol`` and a call that sends ``x`` as binary data and returns the output."""
    if protocol == "grpc":
        import tritonclient.grpc as client

        c = client.InferenceServerClient(url=address)
        kw: dict = {}
    else:
        import tritonclient.http as client

        c = client.InferenceServerClient(url=address, connection_timeout=60, network_timeout=60)
        kw = {"binary_data": True}
    inp = client.InferInput(entry.input.name, list(x.shape), dtype(entry.input.dtype).kserve)
    inp.set_data_from_numpy(x, **kw)
    out = [client.InferRequestedOutput(entry.output.name, **kw)]
    return lambda: c.infer(model, [inp], outputs=out).as_numpy(entry.output.name)


@dataclass
class _Tally:
    """What the clients saw, shared between their threads."""

    latencies: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _client(infer: Callable[[], np.ndarray], expected: np.ndarray, stop: float, tally: _Tally) -> None:
    """Infer until ``stop`` (perf_counter), every answer checked against ``expected``."""
    while time.perf_counter() < stop:
        t = time.perf_counter()
        try:
            bad = float(np.abs(infer() - expected).max()) > FP32_ATOL
        except Exception as exc:  # every failure is counted, none may stop the test
            with tally.lock:
                tally.errors.append(f"{type(exc).__name__}: {str(exc)[:200]}")
            continue
        with tally.lock:
            tally.latencies.append(time.perf_counter() - t)
            if bad:
                tally.errors.append("wrong output")


def _drive(pid: int, workers: list[threading.Thread]) -> tuple[list[tuple[float, int]], float]:
    """Run the client threads while sampling the server's memory each second: ((seconds, RSS KiB) samples, wall s)."""
    rss = [(0.0, rss_kib(pid) or 0)]
    t0 = time.perf_counter()
    for w in workers:
        w.start()
    while any(w.is_alive() for w in workers):
        time.sleep(1.0)
        rss.append((time.perf_counter() - t0, rss_kib(pid) or 0))
    for w in workers:
        w.join()
    return rss, time.perf_counter() - t0


def _rss_mib(rss: list[tuple[float, int]]) -> dict:
    """Server memory idle and at most in the first and second half of the run (MiB)."""
    during = [r for t, r in rss if t > 0]
    half = len(during) // 2
    return {
        "idle": round(rss[0][1] / 1024, 1),
        "first_half_max": round(max(during[:half] or [0]) / 1024, 1),
        "second_half_max": round(max(during[half:] or [0]) / 1024, 1),
    }


def _golden(pack_dir: Path):
    """(manifest, one golden adapter input, its golden output)."""
    from safetensors.numpy import load_file

    manifest = load_manifest(pack_dir)
    golden = load_file(str(pack_dir / manifest.golden.file))
    return manifest, golden["adapter.input"][:1], golden["adapter.output"][:1]


def _run(proc: subprocess.Popen, addresses: dict, protocol: str, clients: int, seconds: float, pack_dir: Path) -> dict:
    """``clients`` concurrent clients of ``protocol`` against a running server for ``seconds``."""
    manifest, x, expected = _golden(pack_dir)
    entry, model = manifest.models["adapter"], f"{manifest.name}.adapter"
    infers = [_infer_fn(protocol, addresses[protocol], model, entry, x) for _ in range(clients)]
    tally, stop = _Tally(), time.perf_counter() + seconds
    workers = [threading.Thread(target=_client, args=(f, expected, stop, tally)) for f in infers]
    rss, wall = _drive(proc.pid, workers)
    lat = np.array(tally.latencies) * 1e3
    return {
        "pack": manifest.name,
        "model": model,
        "protocol": protocol,
        "clients": clients,
        "seconds": round(wall, 1),
        "requests": len(lat),
        "errors": len(tally.errors),
        "first_errors": tally.errors[:5],
        "throughput_per_s": round(len(lat) / wall, 2) if wall else 0.0,
        "latency_ms": {p: round(float(np.percentile(lat, q)), 1) for p, q in (("p50", 50), ("p90", 90), ("p99", 99))}
        if len(lat)
        else {},
        "server_rss_mib": _rss_mib(rss),
        "tensor": {"input": list(x.shape), "output": list(expected.shape)},
    }


def _ready(addresses: dict) -> None:
    with urllib.request.urlopen(f"http://{addresses['http']}/v2/health/ready", timeout=30):
        pass


def load_test(
    pack_dir: str | Path, clients: int = 4, seconds: float = 20.0, server_threads: int = 1, protocol: str = "http"
) -> dict:
    """Concurrent binary infers of one protocol against a served pack's adapter: latency percentiles, errors and
    server memory. The server is started for this test and stopped after it."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r}: expected one of {', '.join(PROTOCOLS)}")
    __import__(f"tritonclient.{protocol}")  # a clear ImportError before the server starts
    proc, addresses = _start_server(Path(pack_dir), server_threads)
    try:
        _ready(addresses)
        r = _run(proc, addresses, protocol, clients, seconds, Path(pack_dir))
    finally:
        _stop_server(proc)
    return {**r, "server_threads": server_threads}


def _in_process_ms(pack_dir: Path, threads: int, runs: int) -> float:
    """Median ``Engine.run`` of the adapter on the golden input, in this process."""
    from .engine import Engine

    manifest, x, _ = _golden(pack_dir)
    engine = Engine(threads=threads)
    engine.load(pack_dir)
    ts = []
    for k in range(runs + 3):
        t = time.perf_counter()
        engine.run(manifest.name, "adapter", x)
        if k >= 3:  # warm-up runs are not counted
            ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def serve_bench(
    pack_dir: str | Path,
    clients: tuple[int, ...] = (1, 4),
    protocols: tuple[str, ...] = PROTOCOLS,
    seconds: float = 10.0,
    server_threads: int = 1,
    runs: int = 30,
) -> dict:
    """Every protocol at every client count against one ``stamp serve`` process, and the one-client p50 round
    trip against the in-process call (measured first, the server idle; goal :data:`ROUND_TRIP_GOAL`)."""
    pack_dir = Path(pack_dir)
    for p in protocols:
        if p not in PROTOCOLS:
            raise ValueError(f"protocol {p!r}: expected one of {', '.join(PROTOCOLS)}")
        __import__(f"tritonclient.{p}")
    proc, addresses = _start_server(pack_dir, server_threads)
    try:
        _ready(addresses)
        inproc = _in_process_ms(pack_dir, server_threads, runs)
        results = [_run(proc, addresses, p, n, seconds, pack_dir) for p in protocols for n in clients]
    finally:
        _stop_server(proc)
    scale, plus = ROUND_TRIP_GOAL
    trips = {r["protocol"]: r["latency_ms"].get("p50") for r in results if r["clients"] == 1}
    return {
        "server_threads": server_threads,
        "seconds": seconds,
        "in_process_ms": round(inproc, 2),
        "runs": results,
        "round_trip": {
            p: {
                "p50_ms": ms,
                "over_in_process": None if ms is None else round(ms / inproc, 3),
                "goal_ms": round(scale * inproc + plus, 2),
                "within_goal": ms is not None and ms <= scale * inproc + plus,
            }
            for p, ms in trips.items()
        },
    }
