"""``make test-integration``: the wheel installed into a fresh virtual environment runs the smoke demo from
outside the checkout, and a headless browser renders its report without errors or network requests.
Slow (an install and a demo), so the default suite leaves them out (``-m "not integration"``)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import urllib.parse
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


def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        if path := shutil.which(name):
            return path
    return None


BROWSER_HOSTS = ("google.com", "googleapis.com", "gvt1.com")  # Chromium's own background services


def _render(page: Path, shot: Path, netlog: Path) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Screenshot ``page`` headless; returns the run and the URLs the page (not the browser) requested."""
    result = subprocess.run(
        [
            _browser(),
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-background-networking",
            "--enable-logging=stderr",
            "--v=0",
            f"--log-net-log={netlog}",
            f"--screenshot={shot}",
            "--window-size=1280,4000",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    urls = set(re.findall(r'"url":"([^"]+)"', netlog.read_text())) if netlog.exists() else set()
    own = {u for u in urls if urllib.parse.urlparse(u).hostname.endswith(BROWSER_HOSTS)}
    return result, {u for u in urls - own if not u.startswith(("file:", "data:"))}


@pytest.mark.skipif(_browser() is None, reason="no headless Chromium here (apt install chromium)")
def test_a_headless_browser_renders_the_report_offline(installed_demo, tmp_path):
    _, demo = installed_demo
    bad = tmp_path / "bad.html"  # the check can fail: a page that loads an image from the network
    bad.write_text('<html><body><img src="http://example.com/x.png"></body></html>')
    _, requested = _render(bad, tmp_path / "bad.png", tmp_path / "bad.json")
    assert "http://example.com/x.png" in requested
    shot = tmp_path / "report.png"
    result, requested = _render(demo / "report.html", shot, tmp_path / "net.json")
    assert shot.exists() and shot.stat().st_size > 10_000, result.stderr[-2000:]
    console = [line for line in result.stderr.splitlines() if "CONSOLE" in line]
    assert not console, console  # no script errors, no blocked loads (the page's CSP reports them here)
    assert not requested, requested
    shutil.copy(shot, demo / "report_screenshot.png")
