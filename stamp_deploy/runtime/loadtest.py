"""Load test of ``stamp serve`` from a second process on loopback (no torch).

The server runs as its own process (``stamp serve PACK --port 0``); this
process drives several concurrent KServe v2 clients for a bounded time, checks
every answer against the pack's golden output, and samples the server's
resident memory (``/proc/PID/status``) while it runs.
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

__all__ = ["load_test", "rss_kib"]


def rss_kib(pid: int | None = None) -> int | None:
    """Resident memory of a process (default: this one) in KiB, from /proc; None where unavailable."""
    pid = os.getpid() if pid is None else pid
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.M)
    return int(m.group(1)) if m else None


def _start_server(pack_dir: Path, threads: int) -> tuple[subprocess.Popen, str]:
    stamp = Path(sys.executable).with_name("stamp")
    cmd = [str(stamp), "serve", str(pack_dir), "--port", "0", "--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "COLUMNS": "400"})
    deadline = time.time() + 120
    lines = []
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"at (http://127\.0\.0\.1:\d+)", line)
        if m:
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep the pipe drained
            return proc, m.group(1)
    proc.kill()
    raise RuntimeError(f"stamp serve did not start: {''.join(lines)[-2000:]}")


@dataclass
class _Tally:
    """What the clients saw, shared between their threads."""

    latencies: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _client(url: str, model: str, entry, x: np.ndarray, expected: np.ndarray, stop: float, tally: _Tally) -> None:
    """One KServe v2 binary client inferring until ``stop`` (perf_counter), every answer checked."""
    import tritonclient.http as http

    c = http.InferenceServerClient(url=url.split("://", 1)[1], connection_timeout=60, network_timeout=60)
    inp = http.InferInput(entry.input.name, list(x.shape), dtype(entry.input.dtype).kserve)
    inp.set_data_from_numpy(x, binary_data=True)
    out = [http.InferRequestedOutput(entry.output.name, binary_data=True)]
    while time.perf_counter() < stop:
        t = time.perf_counter()
        try:
            got = c.infer(model, [inp], outputs=out).as_numpy(entry.output.name)
            bad = float(np.abs(got - expected).max()) > FP32_ATOL
        except Exception as exc:  # every failure is counted, none may stop the test
            with tally.lock:
                tally.errors.append(f"{type(exc).__name__}: {str(exc)[:200]}")
            continue
        with tally.lock:
            tally.latencies.append(time.perf_counter() - t)
            if bad:
                tally.errors.append("wrong output")


def _drive(proc: subprocess.Popen, url: str, clients: int, client: Callable[[], None]) -> tuple[list[tuple[float, int]], float]:
    """Once the server is ready, run ``clients`` threads of ``client`` while sampling the server's memory each
    second; the server is stopped afterwards whatever happens. Returns ((seconds, RSS KiB) samples, wall seconds)."""
    rss: list[tuple[float, int]] = []
    try:
        with urllib.request.urlopen(f"{url}/v2/health/ready", timeout=30):
            pass
        rss.append((0.0, rss_kib(proc.pid) or 0))
        t0 = time.perf_counter()
        workers = [threading.Thread(target=client) for _ in range(clients)]
        for w in workers:
            w.start()
        while any(w.is_alive() for w in workers):
            time.sleep(1.0)
            rss.append((time.perf_counter() - t0, rss_kib(proc.pid) or 0))
        for w in workers:
            w.join()
        wall = time.perf_counter() - t0
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    return rss, wall


def _rss_mib(rss: list[tuple[float, int]]) -> dict:
    """Server memory idle and at most in the first and second half of the run (MiB)."""
    during = [r for t, r in rss if t > 0]
    half = len(during) // 2
    return {"idle": round(rss[0][1] / 1024, 1),
            "first_half_max": round(max(during[:half] or [0]) / 1024, 1),
            "second_half_max": round(max(during[half:] or [0]) / 1024, 1)}


def load_test(pack_dir: str | Path, clients: int = 4, seconds: float = 20.0, server_threads: int = 1) -> dict:
    """Concurrent binary infers against a served pack's adapter; latency percentiles, errors and server memory."""
    import tritonclient.http  # noqa: F401  (a clear ImportError before the server starts)

    pack_dir = Path(pack_dir)
    manifest = load_manifest(pack_dir)
    from safetensors.numpy import load_file

    golden = load_file(str(pack_dir / manifest.golden.file))
    x, expected = golden["adapter.input"][:1], golden["adapter.output"][:1]
    entry = manifest.models["adapter"]
    model = f"{manifest.name}.adapter"
    proc, url = _start_server(pack_dir, server_threads)
    tally = _Tally()
    stop = time.perf_counter() + seconds
    rss, wall = _drive(proc, url, clients, lambda: _client(url, model, entry, x, expected, stop, tally))
    latencies, errors = tally.latencies, tally.errors
    lat = np.array(latencies) * 1e3
    return {
        "pack": manifest.name, "model": model, "clients": clients, "seconds": round(wall, 1), "server_threads": server_threads,
        "requests": len(latencies), "errors": len(errors), "first_errors": errors[:5],
        "throughput_per_s": round(len(latencies) / wall, 2) if wall else 0.0,
        "latency_ms": {p: round(float(np.percentile(lat, q)), 1) for p, q in (("p50", 50), ("p90", 90), ("p99", 99))} if len(lat) else {},
        "server_rss_mib": _rss_mib(rss),
        "tensor": {"input": list(x.shape), "output": list(expected.shape)},
    }
