"""``import stamp_deploy as sd``: the front door's examples run as written (docstring doctests), and importing the
package pulls in no torch."""

from __future__ import annotations

import doctest
import os
import subprocess
import sys

import pytest

import stamp_deploy
from stamp_deploy import api


@pytest.mark.slow
def test_the_front_door_examples_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("STAMP_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("STAMP_CACHE", str(tmp_path / "cache"))
    result = doctest.testmod(api, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, raise_on_error=False)
    assert result.attempted >= 10
    assert result.failed == 0


def test_every_front_door_name_resolves_to_a_documented_function():
    for name in stamp_deploy._FRONT_DOOR:
        fn = getattr(stamp_deploy, name)
        assert callable(fn) and fn.__doc__, name
    assert set(stamp_deploy._FRONT_DOOR) == set(api.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        stamp_deploy.nope  # noqa: B018


def test_importing_the_package_and_its_runtime_imports_no_torch():
    code = "import sys, stamp_deploy, stamp_deploy.runtime.engine, stamp_deploy.pack.integrity; print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ), timeout=120)
    assert r.stdout.strip() == "False", r.stderr
