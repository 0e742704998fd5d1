"""Fitting a fleet from a plan file: a real `stamp fit-adapter --plan` killed midway and resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from stamp_deploy.cfa.fit import FitRecipe
from stamp_deploy.cfa.plan import deployed_recipes, load_plan, shipped_plans

REPO = Path(__file__).resolve().parents[1]
STAMP = str(Path(sys.executable).with_name("stamp"))
AGENT = "agent4-lidar-pillars-pyramid-dynamic"
USER = "tests.test_agent_models:make_user_model"
DEFAULTS = {
    "protocol": "protocol",
    "loss": "both",
    "train_samples": 100,
    "val_samples": 50,
    "opv2v": None,
    "recipe": {"epochs": 5},
}


def _env(tiny_zoo, tmp_path) -> dict:
    return {
        **os.environ,
        "STAMP_ZOO": str(tiny_zoo["zoo"]),
        "STAMP_CACHE": str(tmp_path / "cache"),
        "OMP_NUM_THREADS": "1",
        "COLUMNS": "200",
    }


def _plan(tmp_path: Path) -> Path:
    pairs = [
        {"agent": a, "loss": loss, "out": f"fits/{name}-{loss}"}
        for a, name in ((AGENT, "agent4"), (USER, "user"))
        for loss in ("both", "feature", "decision")
    ]
    pairs[-1]["recipe"] = {"epochs": 2, "lr": 0.005}  # a per-pair recipe override
    plan = tmp_path / "fleet.json"
    plan.write_text(
        json.dumps(
            {
                "defaults": {"train_samples": 4, "val_samples": 2, "recipe": {"epochs": 1, "hidden": 16, "blocks": 1}},
                "pairs": pairs,
            }
        )
    )
    return plan


def test_interrupted_plan_resumes_and_fits_no_pair_twice(tiny_zoo, tmp_path):
    plan = _plan(tmp_path)
    outs = [p.out for p in load_plan(plan, DEFAULTS)]
    assert len(outs) == 6
    cmd = [STAMP, "fit-adapter", "--plan", str(plan), "--root", str(tiny_zoo["root"])]
    log = open(tmp_path / "first.log", "w")
    first = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(tiny_zoo, tmp_path), cwd=REPO)
    deadline = time.monotonic() + 120
    while sum((o / "fit.json").exists() for o in outs) < 3:  # kill it hard once three pairs are finished
        assert first.poll() is None, (tmp_path / "first.log").read_text()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    first.send_signal(signal.SIGKILL)
    first.wait()
    log.close()
    done = [o for o in outs if (o / "fit.json").exists()]
    assert 3 <= len(done) < 6 and done == outs[: len(done)]  # in plan order
    before = {o: (o / "fit.json").stat().st_mtime_ns for o in done}

    second = subprocess.run(cmd, capture_output=True, text=True, env=_env(tiny_zoo, tmp_path), cwd=REPO, timeout=120)
    assert second.returncode == 0, second.stdout + second.stderr
    lines = second.stdout.splitlines()
    for k, o in enumerate(outs):
        head = f"[{k + 1}/6] "
        skipped = [line for line in lines if line.startswith(head) and "skipped, already fitted and valid" in line]
        fitted = [line for line in lines if line.startswith(head) and ": fitted (" in line]
        assert (len(skipped), len(fitted)) == ((1, 0) if o in before else (0, 1)), (o, second.stdout)
    assert f"plan done: 6 pairs, {6 - len(done)} fitted now, {len(done)} already fitted and skipped" in second.stdout
    for o in outs:  # every pair fitted, once: the finished ones were not rewritten
        assert sorted(p.name for p in o.iterdir()) == ["fit.json", "pair.safetensors"]
        if o in before:
            assert (o / "fit.json").stat().st_mtime_ns == before[o]
    last = json.loads((outs[-1] / "fit.json").read_text())
    assert last["recipe"]["epochs"] == 2 and last["recipe"]["lr"] == 0.005 and last["recipe"]["loss"] == "decision"
    assert json.loads((outs[1] / "fit.json").read_text())["recipe"]["loss"] == "feature"
    # pairs of the same agent and data shared its feature caches
    fits = [json.loads((o / "fit.json").read_text()) for o in outs]
    assert len({f["feature_cache"]["local_train"]["dir"] for f in fits}) == 2
    assert len({f["feature_cache"]["protocol_train"]["dir"] for f in fits}) == 1

    # what "finished and valid" means: a retrained agent makes its pairs stale, and they would be refitted
    from stamp_deploy.cfa.job import fit_status, load_protocol
    from stamp_deploy.cfa.paired_data import data_identity
    from stamp_deploy.zoo.registry import load_model

    pairs = load_plan(plan, DEFAULTS)
    card, _ = load_protocol("protocol", tiny_zoo["zoo"])
    agent = load_model(AGENT, tiny_zoo["zoo"])
    data = data_identity(None, 0, 4, 2)
    assert fit_status(pairs[0].out, agent, card, pairs[0].recipe, data) is None
    with torch.no_grad():
        next(agent.parameters()).add_(1.0)
    assert fit_status(pairs[0].out, agent, card, pairs[0].recipe, data).startswith("stale, refitting (")
    assert (
        fit_status(pairs[0].out, load_model(AGENT, tiny_zoo["zoo"]), card, pairs[1].recipe, data)
        == "fitted with another recipe: refitting"
    )


def test_plan_files_are_checked_before_anything_runs(tmp_path):
    def plan(obj, name="p.json") -> Path:
        p = tmp_path / name
        p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
        return p

    ok = load_plan(
        plan(
            {
                "defaults": {"recipe": {"epochs": 2}},
                "pairs": [{"agent": AGENT}, {"agent": USER, "out": "x", "protocol": "p2"}],
            }
        ),
        DEFAULTS,
    )
    assert (
        ok[0].out == Path("exports/fits/protocol") / AGENT and ok[0].recipe.epochs == 2 and ok[0].train_samples == 100
    )
    assert ok[1].out == tmp_path / "x" and ok[1].protocol == "p2"
    toml = load_plan(
        plan(
            '[defaults]\ntrain_samples = 8\n[[pairs]]\nagent = "a"\nloss = "feature"\n[pairs.recipe]\nlr = 0.002\n',
            "p.toml",
        ),
        DEFAULTS,
    )
    assert toml[0].train_samples == 8 and toml[0].recipe.loss == "feature" and toml[0].recipe.lr == 0.002
    assert toml[0].out == Path("exports/fits/protocol-feature/a")
    bad = [
        ("{", "malformed JSON plan"),
        ({"pairs": []}, "at least one pair"),
        ({"pairs": [{"protocol": "protocol"}]}, r"pairs\[0\]: needs an agent"),
        ({"pairs": [{"agent": "a", "epochs": 3}]}, "unknown key.*epochs"),
        ({"pairs": [{"agent": "a", "recipe": {"epoch": 3}}]}, "recipe must be an object with some of"),
        ({"pairs": [{"agent": "a", "recipe": {"epochs": "3"}}]}, "recipe epochs must be an integer"),
        ({"pairs": [{"agent": "a", "loss": "all"}]}, "--loss must be one of"),
        (
            {"pairs": [{"agent": "a", "out": "same"}, {"agent": "b", "out": "same"}]},
            r"pairs\[1\]: writes the same folder",
        ),
        ({"pairs": [{"agent": "a"}], "extra": 1}, "unknown top-level key"),
        ({"defaults": {"agent": "a"}, "pairs": [{"agent": "a"}]}, "defaults: unknown key"),
    ]
    for obj, match in bad:
        with pytest.raises(ValueError, match=match):
            load_plan(plan(obj), DEFAULTS)
    with pytest.raises(FileNotFoundError, match="no such plan file"):
        load_plan(tmp_path / "missing.json", DEFAULTS)


def test_the_shipped_table_plan_fits_agent3_as_deployed(tmp_path, monkeypatch):
    """The zoo's plan ``table3``: the pairs behind the README's heterogeneous table, in the default folders of the
    current folder; the demo's recipes are the same but for the schedule."""
    monkeypatch.chdir(tmp_path)
    assert "table3" in shipped_plans()
    pairs = {p.agent: p for p in load_plan("table3", DEFAULTS)}
    assert len(pairs) == 4
    for name, p in pairs.items():
        assert (
            p.out.resolve() == (tmp_path / "exports" / "fits" / "protocol" / name).resolve()
            and p.protocol == "protocol"
        )
    a3 = pairs["agent3-lidar-pillars-pyramid-static"].recipe
    assert a3.revert_context == "ego" and (a3.weights.feature_revert, a3.weights.feature_cycle) == (0.0, 0.0)
    assert a3.weights.feature_adapt == 0.5 and a3.epochs == 5
    assert all(pairs[n].recipe == FitRecipe() for n in pairs if not n.startswith("agent3"))
    demo = deployed_recipes("protocol", epochs=2, seed=3)
    assert set(demo) == set(pairs) and all(demo[n] == replace(pairs[n].recipe, epochs=2, seed=3) for n in pairs)
    assert deployed_recipes("protocol-c16") == {}
    with pytest.raises(ValueError, match="not a schedule field"):
        deployed_recipes("protocol", hidden=8)
    with pytest.raises(FileNotFoundError, match="nor a shipped plan"):
        load_plan("no-such-plan", DEFAULTS)


def test_bad_plan_and_arguments_are_one_clear_error(tmp_path):
    from typer.testing import CliRunner

    from stamp_cli.main import app

    p = tmp_path / "p.json"
    p.write_text(json.dumps({"pairs": [{"agent": "a", "recipe": {"epochs": 0}}]}))
    for args, match in (
        (["--plan", str(p), "some-agent"], "give an AGENT to fit, or --plan PLAN"),
        (["--plan", str(p), "--out", "x"], "in a plan each pair has its own"),
        ([AGENT, "--opv2v", str(tmp_path / "nowhere")], "no such OPV2V folder"),
    ):
        r = CliRunner().invoke(app, ["fit-adapter", *args], env={"COLUMNS": "300"})
        assert r.exit_code == 2 and match in r.stderr and "Traceback" not in r.stderr, (args, r.output)
    # and as a user runs it
    r = subprocess.run(
        [STAMP, "fit-adapter", "--plan", str(p)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "COLUMNS": "300"},
    )
    assert r.returncode == 2 and "pairs[0]: invalid fit recipe: epochs 0" in r.stderr and "Traceback" not in r.stderr, (
        r.stderr
    )
