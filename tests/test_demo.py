"""`stamp demo` end to end with tiny settings: the README's main job must keep working."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stamp_deploy.cfa.fit import FitRecipe


@pytest.mark.slow
def test_demo_fits_exports_verifies_serves_and_evaluates(tmp_path):
    stamp = str(Path(sys.executable).with_name("stamp"))
    env = {**os.environ, "STAMP_DATA": str(tmp_path / "data"), "STAMP_CACHE": str(tmp_path / "cache"), "COLUMNS": "200"}
    out = tmp_path / "demo"
    r = subprocess.run(
        [
            stamp,
            "demo",
            "--out",
            str(out),
            "--train-samples",
            "2",
            "--epochs",
            "1",
            "--test-samples",
            "2",
            "--noise",
            "0",
            "--guard-scenes",
            "2",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "demo.json").read_text())
    assert len(summary["packs"]) == 8 and all(
        p["ok"] for p in summary["packs"].values()
    )  # 4 group packs, 4 agent packs
    assert summary["served"]["max_abs_difference_to_in_process"] == 0.0
    block = summary["results"]["sigma=0.0"]
    assert list(block) == ["non-collab", "collab w/o CFA", "STAMP", "STAMP (onnxruntime, fp16 wire)"]
    assert set(block["STAMP"]) == set(summary["agents"])
    assert (out / "alignment.png").read_bytes()[:4] == b"\x89PNG"
    assert "STAMP (onnxruntime, fp16 wire)" in (out / "hetero.md").read_text()
    for name in summary["packs"]:
        assert (out / ("packs" if "--" in name else "agents") / name / "manifest.json").exists()
    assert summary["runtime_vs_torch"]["max_abs_difference"] <= 0.005
    # every pair fitted by the recipe the project deploys (the shipped plan), on the demo's schedule
    for agent, fit_dir in summary["fits"].items():
        recipe = json.loads((Path(fit_dir) / "fit.json").read_text())["recipe"]
        assert recipe["epochs"] == 1
        ego = agent.startswith("agent3")
        assert recipe["revert_context"] == ("ego" if ego else FitRecipe().revert_context), agent
        assert (recipe["weights"]["feature_revert"] == 0.0) == ego, agent
