"""The distribution ships what a non-editable install needs."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join((package, *p.parent.relative_to(ROOT / top).parts))
        for top, package in (("stamp_deploy", "stamp_deploy"), ("cli", "stamp_cli"))
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert found <= listed, f"add to [tool.setuptools].packages: {sorted(found - listed)}"


@pytest.mark.slow
def test_wheel_contains_library_cli_and_zoo(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("stamp_deploy-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "stamp_deploy/world/simulate.py" in names
    assert "stamp_cli/main.py" in names
    assert not any(n.startswith("cli/") for n in names), "the wheel must not install a top-level package named cli"
    assert (
        "stamp_zoo/README.md" in names and "stamp_zoo/plans/table3.json" in names
    )  # the deployed plan, for stamp demo
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "stamp = stamp_cli.main:run" in zipfile.ZipFile(wheel).read(entry).decode()
