"""The vehicle install: the package without extras, in a venv of its own (no system site packages), holds no torch,
runs the README's runtime example on a real signed pack, checks packs with `stamp verify`, and a command of the
training side names the extra it needs."""

from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest
import torch

from stamp_deploy.export.agent_pack import export_agent_pack
from stamp_deploy.export.exporter import export_pack
from stamp_deploy.pack.signing import generate_keys, sign_pack
from stamp_deploy.world.dataset import first_scenes
from stamp_deploy.world.loader import collate_scenes
from stamp_deploy.zoo.registry import load_model

ROOT = Path(__file__).resolve().parents[1]
A4 = "agent4-lidar-pillars-pyramid-dynamic"
NEIGHBOUR = re.compile(r"^wire_[a-z]$")  # the example's received messages: wire_a, wire_b, ...


def runtime_example(readme: str) -> list[tuple[str, str]]:
    """(language, code) of the fenced blocks of the README's runtime example: from the paragraph that starts with
    ``**Runtime engine`` to the next paragraph that starts in bold."""
    lines = readme.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("**Runtime engine")), None)
    assert start is not None, "README.md has no paragraph starting with **Runtime engine"
    blocks, fence, body = [], None, []
    for line in lines[start + 1 :]:
        if fence is None and line.startswith("**"):
            break
        if fence is None and line.startswith("```"):
            fence, body = line[3:].strip(), []
        elif fence is not None and line.startswith("```"):
            blocks.append((fence, "\n".join(body)))
            fence = None
        elif fence is not None:
            body.append(line)
    assert any(lang == "python" for lang, _ in blocks), "the README's runtime example has no python block"
    return blocks


def test_the_runtime_example_is_found_in_a_readme():
    readme = "x\n**Runtime engine (no torch).**\n\n```python\na = 1\n```\n\n```bash\necho\n```\n\n**Serve.**\n```python\nb\n```\n"
    assert runtime_example(readme) == [("python", "a = 1"), ("bash", "echo")]


@pytest.fixture(scope="module")
def vehicle_venv(tmp_path_factory):
    """A venv without system site packages with this repository installed into it without extras (pip builds it)."""
    env = tmp_path_factory.mktemp("vehicle") / "venv"
    venv.create(env, with_pip=True, system_site_packages=False)
    r = subprocess.run(
        [str(env / "bin" / "python"), "-m", "pip", "install", "-q", str(ROOT)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return env / "bin"


@pytest.mark.slow
def test_the_vehicle_install_holds_no_torch(vehicle_venv):
    listed = subprocess.run(
        [str(vehicle_venv / "python"), "-m", "pip", "list", "--format", "json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    names = {p["name"].lower() for p in json.loads(listed)}
    assert "stamp-deploy" in names and "onnxruntime" in names
    assert not names & {"torch", "onnxscript", "shapely", "matplotlib", "kserve"}, sorted(names)
    probe = "import importlib.util as u; print([m for m in ('torch', 'onnxscript', 'shapely') if u.find_spec(m)])"
    r = subprocess.run([str(vehicle_venv / "python"), "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


@pytest.fixture(scope="module")
def shipped(tiny_zoo, tiny_fit, tmp_path_factory):
    """A real group pack and agent pack of the tiny zoo's agent4, signed by a factory key, and one scene's real
    features: the ego's local map and pose, and its neighbours' (agent model encoders, torch side)."""
    base = tmp_path_factory.mktemp("shipped")
    kw = dict(root=tiny_zoo["root"], zoo=tiny_zoo["zoo"])
    export_pack(tiny_fit, base / "pack", guard_scenes=8, **kw)
    export_agent_pack(A4, base / "agent", **kw)
    private, public = generate_keys(base / "factory", "stamp-signing")
    for pack in ("pack", "agent"):
        sign_pack(base / pack, private)
    model = load_model(A4, tiny_zoo["zoo"])
    model.eval()
    scene = next((s for s in first_scenes("val", 8, tiny_zoo["root"]) if len(s.agents) >= 3), None)
    assert scene is not None, "no validation scene with three agents"
    batch = collate_scenes([scene])
    with torch.no_grad():
        features = model.encode(batch).numpy()
    np.savez(base / "scene.npz", features=features, poses=batch.lidar_pose.numpy().astype(np.float64))
    return {"pack": base / "pack", "agent": base / "agent", "public": public, "scene": base / "scene.npz"}


# Runs in the vehicle venv: the example's shell commands first (they make the keys and credentials its Python
# names), then its Python statement by statement; before each statement that reads a message the example does not
# make (wire_a, ...), the neighbours broadcast that frame's messages, signed by credentials of the group's authority.
DRIVER = r"""
import ast, glob, json, subprocess, sys, time
from pathlib import Path

import numpy as np
from stamp_deploy.pack.manifest import load_manifest
from stamp_deploy.pack.signing import generate_keys
from stamp_deploy.runtime.engine import Engine
from stamp_deploy.runtime.trust import issue_credential

config = json.loads(Path(sys.argv[1]).read_text())
scene = np.load(config["scene"])
features, poses = scene["features"], scene["poses"]
for lang, code in config["blocks"]:
    if lang == "bash":
        subprocess.run(["bash", "-euo", "pipefail", "-c", code], check=True)

manifest = load_manifest(config["pack"])
authorities = glob.glob("keys/*authority*.pem")
assert len(authorities) == 1, f"expected one group authority key made by the example's commands, found {authorities}"
senders = []
for k, name in enumerate(config["neighbours"], start=1):
    private, public = generate_keys("neighbours", f"cav-{k}")
    now = time.time()
    Path(f"neighbours/cav-{k}.cred").write_bytes(issue_credential(
        authorities[0], public, f"cav-{k}", manifest.group, manifest.protocol.id, manifest.protocol.version, now - 60,
        now + 3600, model=manifest.agent.ref))
    sender = Engine(trust=config["public"])
    sender.load(config["pack"])
    sender.identify(manifest.group, private, f"neighbours/cav-{k}.cred")
    senders.append((name, k, sender))


def neighbours_broadcast(ns):
    for name, k, sender in senders:
        ns[name] = sender.adapt(manifest.group, features[k:k + 1], sender=f"cav-{k}", pose=poses[k])


ns = {"__name__": "__example__", "local_bev": features[0:1], "own_bev": features[0:1], "my_pose": poses[0],
      "my_capture_time": time.time()}
for lang, code in config["blocks"]:
    if lang != "python":
        continue
    for stmt in ast.parse(code).body:
        read = {n.id for n in ast.walk(stmt) if isinstance(n, ast.Name)}
        if read & set(config["neighbours"]):
            neighbours_broadcast(ns)
        exec(compile(ast.Module([stmt], []), "README.md", "exec"), ns)

receptions = [[(v.sender, v.accepted, v.reason) for v in value.verdicts] for value in ns.values() if hasattr(value, "verdicts")]
outputs = [{k: bool(np.isfinite(a).all()) for k, a in value.items()} for value in ns.values()
           if isinstance(value, dict) and value and all(isinstance(a, np.ndarray) for a in value.values())]
print(json.dumps({"torch": "torch" in sys.modules, "receptions": receptions, "outputs": outputs}))
"""


@pytest.mark.slow
def test_the_readme_runtime_example_runs_in_the_vehicle_install(vehicle_venv, shipped, tmp_path):
    blocks = runtime_example((ROOT / "README.md").read_text(encoding="utf-8"))
    code = "\n".join(c for lang, c in blocks)
    python = "\n".join(c for lang, c in blocks if lang == "python")
    # The files the example names: its packs and agent packs (copies of the real ones) and the key it trusts packs by.
    for path in sorted(set(re.findall(r"exports/packs/[\w.-]+", code))):
        shutil.copytree(shipped["pack"], tmp_path / path)
    for path in sorted(set(re.findall(r"exports/agents/[\w.-]+", code))):
        shutil.copytree(shipped["agent"], tmp_path / path)
    for path in re.findall(r"""trust=["']([^"']+)["']""", python):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(shipped["public"], tmp_path / path)
    bound = {n.id for n in ast.walk(ast.parse(python)) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    neighbours = sorted(
        {n.id for n in ast.walk(ast.parse(python)) if isinstance(n, ast.Name) and NEIGHBOUR.match(n.id)} - bound
    )
    assert 1 <= len(neighbours) <= 2, neighbours  # the scene has three agents: the ego and two neighbours
    config = {
        "blocks": blocks,
        "neighbours": neighbours,
        "pack": str(shipped["pack"]),
        "public": str(shipped["public"]),
        "scene": str(shipped["scene"]),
    }
    (tmp_path / "config.json").write_text(json.dumps(config))
    (tmp_path / "driver.py").write_text(DRIVER)
    env = {"PATH": f"{vehicle_venv}:/usr/bin:/bin", "HOME": str(tmp_path)}
    r = subprocess.run(
        [str(vehicle_venv / "python"), "driver.py", "config.json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert result["torch"] is False
    # The example trusts the group and receives the neighbours' frame: every message accepted, by the guard too.
    assert any(len(v) == len(neighbours) and all(ok for _, ok, _ in v) for v in result["receptions"]), result[
        "receptions"
    ]
    assert result["outputs"] and all(all(o.values()) for o in result["outputs"]), result["outputs"]


@pytest.mark.slow
def test_stamp_verify_checks_integrity_and_signature_without_torch(vehicle_venv, shipped, tmp_path):
    stamp = str(vehicle_venv / "stamp")
    env = {"PATH": f"{vehicle_venv}:/usr/bin:/bin", "HOME": str(tmp_path)}

    def run(*args):
        return subprocess.run([stamp, *args], capture_output=True, text=True, env=env, timeout=120)

    assert "serve" in run("--help").stdout
    for pack in (shipped["pack"], shipped["agent"]):
        r = run("verify", str(pack), "--trust", str(shipped["public"]), "--json")
        assert r.returncode == 0, r.stdout + r.stderr
        report = json.loads(r.stdout)
        assert report["ok"] and report["integrity"]["ok"] and report["parity"] is None and report["signed"]
        assert "parity not checked" in r.stderr and "stamp-deploy[train]" in r.stderr
    _, other = generate_keys(tmp_path / "other", "other")
    r = run("verify", str(shipped["pack"]), "--trust", str(other))
    assert r.returncode == 1 and "signature check failed" in r.stdout
    r = run("verify", str(shipped["pack"]), "--parity")
    assert r.returncode == 2 and "stamp-deploy[train]" in r.stderr and "Traceback" not in r.stderr
    r = run("demo", "--out", str(tmp_path / "demo"))  # the training side: a clear line, not a traceback
    assert r.returncode == 2 and "pip install 'stamp-deploy[train]'" in r.stderr and "Traceback" not in r.stderr, (
        r.stderr
    )
    r = run("serve", str(shipped["pack"]), "--port", "0", "--grpc-port", "-1")  # the server is an extra too
    assert r.returncode == 2 and "stamp-deploy[serve]" in r.stderr and "Traceback" not in r.stderr, r.stderr
    # Where the training side is installed, --no-parity is the same integrity-only report.
    here = Path(sys.executable).with_name("stamp")
    r = subprocess.run(
        [str(here), "verify", str(shipped["pack"]), "--trust", str(shipped["public"]), "--no-parity", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and json.loads(r.stdout)["parity"] is None and "--no-parity" in r.stderr, (
        r.stdout + r.stderr
    )
