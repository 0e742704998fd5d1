"""``stamp bench flood``: what one flooded frame costs the engine, in time and memory.

Two frames that a member of a group (or several) can send a vehicle, at the
paper's shapes (local 256x64x64, protocol 64x128x128, a random pack with a
guard profile), each given to one :meth:`Engine.receive
<stamp_deploy.runtime.engine.Engine.receive>` call with the ego's own protocol
map (so the guard runs all its tests):

* ``one-sender``: N signed messages (default 1000) of one sender, each with its
  own timestamp, all fresh;
* ``two-models``: N signed messages (default 160) of N senders, half of whose
  credentials name model a and half model b, every message plausible (the ego's
  own protocol map as each sender sees it, slightly noised:
  :func:`stamp_deploy.export.frame.plausible_traffic`).

Each case runs in a fresh Python process that imports no torch (what a vehicle
runs): it builds and signs the frame's messages, then resets its peak resident
memory (``/proc/self/clear_refs``) and times the one ``receive`` call. Reported:
the call's wall time, its peak resident memory above what the process held just
before the call (the frame's messages included in the latter), and what it
accepted and refused, by reason. The child's address space is capped
(``memory_cap_gib`` above its size before the call) and its time limited
(``timeout_s``), so that a frame that would take the machine's memory or the
afternoon is reported as not finished, with the peak seen until then (the parent
reads the child's peak while it runs).

``guard_alone``: the guard of that pack (views and decision, as the engine runs
it) on frames of 20, 80 and 160 messages of two models, in this process: how its
cost grows with a frame's size, which the engine's :class:`Limits` bound.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..spec import FeatureSpec

__all__ = ["CASES", "flood_bench", "run_case", "guard_alone"]

CASES = ("one-sender", "two-models")
_POLL_S = 0.05


def _status_kib(pid: int | str, field: str) -> int | None:
    """A ``VmHWM``/``VmRSS``/``VmSize`` line of ``/proc/PID/status`` in KiB (None: gone, or not Linux)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _case_messages(case: dict, data: dict, members) -> list[bytes]:
    from .frame import signed_message

    now, group = case["now"], case["group"]
    if case["name"] == "one-sender":
        ident = members.identity("cav-0", group)
        n = case["messages"]  # distinct timestamps, newest first, all within the freshness window
        return [
            signed_message(ident, group, now - 0.15 * i / n, data["poses"][0], data["traffic"][0]) for i in range(n)
        ]
    return [
        signed_message(members.identity(f"cav-{i}", group), group, now - 0.01, data["poses"][i], data["traffic"][i])
        for i in range(case["messages"])
    ]


def run_case(spec_path: str) -> None:
    """The child of one case (``python -c``): build its frame, time one ``Engine.receive``, write the result."""
    from ..runtime.engine import Engine
    from .frame import Members

    case = json.loads(Path(spec_path).read_text())
    folder = Path(case["folder"])
    data = {
        "traffic": np.load(folder / "traffic.npy", mmap_mode="r"),
        "poses": json.loads((folder / "poses.json").read_text()),
    }
    members = Members(
        folder / "trust",
        {g: tuple(map(Path, v)) for g, v in case["authorities"].items()},
        {m: tuple(map(Path, v)) for m, v in case["keys"].items()},
        {(m, g): Path(p) for m, g, p in case["credentials"]},
    )
    engine = Engine(threads=case["threads"], clock=lambda: case["now"])
    members.trusted_by(engine)
    engine.load(case["pack"])
    messages = _case_messages(case, data, members)
    own_protocol = engine.run(engine.for_group(case["group"]).name, "adapter", np.load(folder / "own.npy"))
    del data
    out = {"messages": len(messages), "message_bytes": sum(map(len, messages)), "torch_loaded": "torch" in sys.modules}
    try:
        Path("/proc/self/clear_refs").write_text("5")  # the peak resident memory from here on
    except OSError:
        out["peak_reset"] = False  # the peak then includes building the frame
    out["rss_before_kib"] = _status_kib("self", "VmRSS")
    size = _status_kib("self", "VmSize")
    cap = int(size * 1024 + case["memory_cap_gib"] * (1 << 30))
    resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))
    Path(case["started"]).write_text(json.dumps(out))
    t = time.perf_counter()
    try:
        r = engine.receive(messages, [0.0] * 6, now=case["now"], own_protocol=own_protocol)
    except BaseException as exc:  # noqa: BLE001 - a flood that breaks the engine is a result too
        out.update(finished=False, why=f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}")
    else:
        out.update(
            finished=True,
            accepted=len(r.accepted),
            refused=dict(Counter(v.reason for v in r.refused)),
            guard_judged=sum(v.guard is not None for v in r.verdicts),
        )
    out["receive_s"] = time.perf_counter() - t
    out["hwm_kib"] = _status_kib("self", "VmHWM")
    Path(case["result"]).write_text(json.dumps(out))


def _run_child(case: dict, timeout_s: float) -> dict:
    """Run one case in a fresh process; its result, or what was seen of it when it died or ran out of time."""
    started, result = Path(case["started"]), Path(case["result"])
    spec = Path(case["folder"]) / f"{case['name']}.json"
    spec.write_text(json.dumps(case))
    code = "import sys; from stamp_deploy.export.flood import run_case; run_case(sys.argv[1])"
    child = subprocess.Popen([sys.executable, "-c", code, str(spec)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    seen, t0, t_call, why = 0, time.monotonic(), None, None
    while child.poll() is None:
        if started.exists():
            t_call = t_call or time.monotonic()
            seen = max(seen, _status_kib(child.pid, "VmHWM") or 0)
            if time.monotonic() - t_call > timeout_s:
                child.kill()
                why = f"stopped after {timeout_s:g} s"
        elif time.monotonic() - t0 > timeout_s + 600:  # building the frame took far too long
            child.kill()
            why = "stopped while building the frame"
        time.sleep(_POLL_S)
    log = child.stdout.read().decode(errors="replace") if child.stdout else ""
    if result.exists():
        out = json.loads(result.read_text())
    else:
        out = json.loads(started.read_text()) if started.exists() else {}
        out.update(
            finished=False,
            why=why or f"the process ended with code {child.returncode}: {log.strip()[-300:]}",
            hwm_kib=seen,
            receive_s=None if t_call is None else time.monotonic() - t_call,
        )
    before = out.get("rss_before_kib") or 0
    out["peak_mib"] = round(max((out.get("hwm_kib") or 0) - before, 0) / 1024, 1)
    out["rss_before_mib"] = round(before / 1024, 1)
    return {"name": case["name"], **out}


def guard_alone(
    guard,
    traffic: np.ndarray,
    poses: Sequence,
    models: Sequence[str],
    own_protocol: np.ndarray,
    spec: FeatureSpec,
    counts: Sequence[int],
) -> list[dict]:
    """Seconds the guard takes to judge a frame of the first n messages (views and decision), for n in ``counts``."""
    from ..runtime.guard import message_theta

    ego, out = [0.0] * 6, []
    for n in counts:
        t = time.perf_counter()
        views = [guard.view(np.asarray(traffic[i][0]), message_theta(poses[i], ego, spec), models[i]) for i in range(n)]
        judged = guard.decide(views, own_protocol)
        out.append({"messages": n, "s": round(time.perf_counter() - t, 4), "accepted": sum(j.accepted for j in judged)})
    return out


def flood_bench(
    threads: int = 2,
    one_sender: int = 1000,
    two_models: int = 160,
    timeout_s: float = 600,
    guard_counts: Sequence[int] = (20, 80, 160),
    memory_cap_gib: float = 8.0,
    local: FeatureSpec | None = None,
    protocol: FeatureSpec | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """The two flooded frames of the module docstring, each in a fresh process, and the guard alone (the paper's
    shapes unless ``local`` and ``protocol`` say otherwise)."""
    import torch

    from ..cfa.translator import AdapterReverterPair
    from ..results import machine_summary
    from ..runtime.guard import Guard
    from ..runtime.reception import Limits
    from .bench import PAPER_LOCAL, PAPER_PROTOCOL
    from .frame import Members, plausible_traffic, random_pack, sender_model, sender_poses, traffic_profile

    local, protocol = local or PAPER_LOCAL, protocol or PAPER_PROTOCOL
    say = progress or (lambda msg: None)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    pair = AdapterReverterPair(local, protocol).eval()
    rng = np.random.default_rng(0)
    own = rng.standard_normal((1, *local.shape), dtype=np.float32)
    with torch.no_grad():
        own_protocol = pair.adapter(torch.from_numpy(own)).numpy()[0]
    n = max(two_models, max(guard_counts, default=1), 1)
    say(f"the traffic of {n} senders of two models")
    poses = sender_poses(n, rng)
    traffic = plausible_traffic(own_protocol, poses, protocol, rng)
    models = [sender_model(i) for i in range(n)]
    kept = min(Limits().max_senders, two_models)  # what the engine judges of the two-models frame
    profile = traffic_profile(
        own_protocol,
        [[(traffic[i], poses[i], models[i]) for i in range(kept)], [(traffic[0], poses[0], models[0])]],
        protocol,
    )
    say("the guard alone at " + ", ".join(map(str, guard_counts)) + " messages")
    alone = guard_alone(Guard(profile), traffic, poses, models, own_protocol, protocol, guard_counts)
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        np.save(folder / "traffic.npy", traffic[: max(two_models, 1)])
        np.save(folder / "own.npy", own)
        (folder / "poses.json").write_text(json.dumps(poses))
        members = Members.issue(folder / "trust", ("g1",), {f"cav-{i}": models[i] for i in range(max(two_models, 1))})
        say(f"exporting a random pack at {list(local.shape)} -> {list(protocol.shape)} with a guard")
        pack = random_pack(folder / "g1", pair, "g1--random", "g1", guard=profile)
        for name, count in zip(CASES, (one_sender, two_models)):
            say(f"case {name}: {count} messages in one frame, in a fresh process")
            case = {
                "name": name,
                "messages": count,
                "folder": str(folder),
                "pack": str(pack),
                "group": "g1",
                "threads": threads,
                "now": 1_800_000_000.0,
                "memory_cap_gib": memory_cap_gib,
                "started": str(folder / f"{name}.started"),
                "result": str(folder / f"{name}.result"),
                "authorities": {g: [str(p) for p in v] for g, v in members.authorities.items()},
                "keys": {m: [str(p) for p in v] for m, v in members.keys.items()},
                "credentials": [[m, g, str(p)] for (m, g), p in members.credentials.items()],
            }
            cases.append({**_run_child(case, timeout_s), "messages": count})
    return {
        "threads": threads,
        "shapes": {"local": list(local.shape), "protocol": list(protocol.shape)},
        "limits": asdict(Limits()),
        "machine": machine_summary(),
        "memory": "peak resident memory (VmHWM, reset by /proc/self/clear_refs before the call) less the resident "
        "memory just before the call, in a fresh process per case that imports no torch",
        "memory_cap_gib": memory_cap_gib,
        "timeout_s": timeout_s,
        "cases": cases,
        "guard_alone": alone,
    }
