"""The `stamp` console script, run as a user runs it (a real subprocess)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

STAMP = shutil.which("stamp") or str(Path(sys.executable).with_name("stamp"))


def run(*args, env=None, timeout=300):
    full_env = {**os.environ, "COLUMNS": "200", **(env or {})}
    return subprocess.run([STAMP, *args], capture_output=True, text=True, env=full_env, timeout=timeout)


def test_help_lists_command_groups():
    r = run("--help")
    assert r.returncode == 0, r.stderr
    assert "world" in r.stdout
    r = run("world", "--help")
    for cmd in ("generate", "preview", "stats", "to-opv2v", "read-opv2v"):
        assert cmd in r.stdout


def test_preview_writes_a_png(tmp_path):
    out = tmp_path / "figs" / "preview.png"
    r = run("world", "preview", "--out", str(out), "--scene-seed", "3")
    assert r.returncode == 0, r.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    from PIL import Image

    w, h = Image.open(out).size
    assert w > 1000 and h > 600


def test_generate_stats_and_opv2v_round_trip(tmp_path):
    root = tmp_path / "data"
    r = run("world", "generate", "--root", str(root), "--train", "0", "--val", "0", "--test", "3", "--workers", "1")
    assert r.returncode == 0, r.stderr
    js = tmp_path / "stats.json"
    r = run("world", "stats", "--root", str(root), "--split", "test", "--json", str(js))
    assert r.returncode == 0, r.stderr
    import json

    stats = json.loads(js.read_text())
    assert stats["frames"] == 3 and 0 <= stats["own_fraction"] <= stats["union_fraction"] <= 1
    opv = tmp_path / "opv2v"
    r = run("world", "to-opv2v", "--root", str(root), "--split", "test", "--limit", "2", "--out", str(opv))
    assert r.returncode == 0, r.stderr
    r = run("world", "read-opv2v", str(opv), "--split", "test")
    assert r.returncode == 0, r.stderr
    assert "2 frames" in r.stdout

    # bad input: a malformed yaml and a truncated .pcd name the file, exit 2, no traceback
    yaml_file = sorted(opv.glob("test/*/*/*.yaml"))[0]
    yaml_file.write_text("lidar_pose: [1, 2\n")
    r = run("world", "read-opv2v", str(opv), "--split", "test")
    assert r.returncode == 2
    assert yaml_file.name in r.stderr and "Traceback" not in r.stderr
    shutil.rmtree(opv)
    run("world", "to-opv2v", "--root", str(root), "--split", "test", "--limit", "1", "--out", str(opv))
    pcd = sorted(opv.glob("test/*/*/*.pcd"))[0]
    pcd.write_bytes(pcd.read_bytes()[:-100])
    r = run("world", "read-opv2v", str(opv), "--split", "test")
    assert r.returncode == 2 and pcd.name in r.stderr and "Traceback" not in r.stderr
    png = sorted(opv.glob("test/*/*/*_camera2.png"))[0]
    pcd.unlink()
    shutil.rmtree(opv)
    run("world", "to-opv2v", "--root", str(root), "--split", "test", "--limit", "1", "--out", str(opv))
    png.unlink()
    r = run("world", "read-opv2v", str(opv), "--split", "test")
    assert r.returncode == 2 and png.name in r.stderr and "Traceback" not in r.stderr


def test_an_unknown_split_is_a_clear_error(tmp_path):
    """A missing split is generated (every command that reads one does); a split the world does not have is a one-line error."""
    r = run("world", "stats", "--root", str(tmp_path), "--split", "holdout")
    assert r.returncode == 2 and "unknown split 'holdout'; expected one of train, val, test" in r.stderr
    assert "Traceback" not in r.stderr and not any(tmp_path.iterdir())
