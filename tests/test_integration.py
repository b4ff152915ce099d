"""``make test-integration``: the wheel installed into a fresh virtual environment runs the smoke demo from
outside the checkout and writes a summary that validates against the schema (the report's browser check runs
in the default suite, tests/test_report.py). Slow (an install and a demo), so the default suite leaves it
out (``-m "not integration"``)."""

from __future__ import annotations

import json
import os
import subprocess
import venv
from pathlib import Path

import pytest

from .helpers import build_wheel

pytestmark = pytest.mark.integration

ROOT = Path(__file__).parents[1]
TORCH_SPEC = os.environ.get("TORCH_SPEC", "torch==2.13.0")  # as in the Makefile: the local CPU build


@pytest.fixture(scope="module")
def installed_demo(tmp_path_factory):
    """(python of a fresh venv with the wheel installed, the smoke demo folder it wrote)."""
    root = tmp_path_factory.mktemp("wheel")
    wheel = build_wheel(root)
    venv.create(root / "venv", with_pip=True)
    python = root / "venv" / "bin" / "python"
    pip = [str(python), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, *TORCH_SPEC.split()], check=True)
    subprocess.run([*pip, str(wheel)], check=True)
    elsewhere = root / "elsewhere"  # not the checkout: nothing may come from the source tree
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run(
        [str(root / "venv" / "bin" / "vla-shield"), "demo", "--preset", "smoke", "--out", "demo"],
        check=True,
        cwd=elsewhere,
        env=env,
    )
    return python, elsewhere / "demo"


def test_the_installed_wheel_runs_the_smoke_demo_outside_the_checkout(installed_demo):
    python, demo = installed_demo
    where = subprocess.run(
        [str(python), "-c", "import vlashield; print(vlashield.__file__)"], capture_output=True, text=True
    ).stdout
    assert "site-packages" in where and str(ROOT) not in where
    check = "from vlashield.report import validate_summary; import json, sys; "
    check += "validate_summary(json.load(open(sys.argv[1])))"
    subprocess.run([str(python), "-c", check, str(demo / "summary.json")], check=True)
    summary = json.loads((demo / "summary.json").read_text())
    assert summary["closed_loop"]["chosen"]["rows"]
