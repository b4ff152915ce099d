"""Headless Chromium for the report checks: a page's requests, console and what it decoded.

``render`` screenshots a page and returns the URLs the page (not the browser's own services) requested;
``probe`` loads a copy of a page with a script added (the page's CSP widened to run it, nothing else
changed) and returns what the script found after load: every image's decoded size, the section headings
and each table's first header row; ``video_frame`` loads a video into a ``<video>`` element and
returns its first frame's decoded size (0 x 0: none could be decoded).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import urllib.parse
from pathlib import Path

BROWSER_HOSTS = ("google.com", "googleapis.com", "gvt1.com")  # Chromium's own background services
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-background-networking"]  # fmt: skip
MISSING = "no headless Chromium here (.ci/run installs it: apt-get install -y chromium)"


def browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        if path := shutil.which(name):
            return path
    return None


def render(page: Path, shot: Path, netlog: Path) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Screenshot ``page`` headless; returns the run and the URLs the page requested."""
    result = subprocess.run(
        [browser(), *FLAGS, "--enable-logging=stderr", "--v=0", f"--log-net-log={netlog}",
         f"--screenshot={shot}", "--window-size=1280,4000", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    urls = set(re.findall(r'"url":"([^"]+)"', netlog.read_text())) if netlog.exists() else set()
    own = {u for u in urls if (urllib.parse.urlparse(u).hostname or "").endswith(BROWSER_HOSTS)}
    return result, {u for u in urls - own if not u.startswith(("file:", "data:"))}


def console_lines(result: subprocess.CompletedProcess) -> list[str]:
    return [line for line in result.stderr.splitlines() if "CONSOLE" in line]


PAGE_PROBE = """<script>
window.addEventListener('load', () => {
  const found = {
    images: [...document.images].map(i => ({alt: i.alt, complete: i.complete, width: i.naturalWidth,
                                             height: i.naturalHeight})),
    headings: [...document.querySelectorAll('h2')].map(h => h.textContent),
    tables: [...document.querySelectorAll('table')].map(t => {
      let h = t.previousElementSibling; while (h && !/^H[23]$/.test(h.tagName)) h = h.previousElementSibling;
      return {section: h ? h.textContent : '', header: [...t.querySelectorAll('tr:first-child th')]
              .map(c => c.textContent)};
    }),
  };
  const out = document.createElement('pre'); out.id = 'probe'; out.textContent = JSON.stringify(found);
  document.body.appendChild(out);
});
</script>"""

VIDEO_PROBE = """<html><head><meta http-equiv="Content-Security-Policy"
content="default-src 'none'; script-src 'unsafe-inline'; media-src 'self'"></head><body>
<video id="v" src="{src}" muted preload="auto"></video><pre id="probe">pending</pre>
<script>
const v = document.getElementById('v'), out = document.getElementById('probe');
v.addEventListener('loadeddata', () => {{
  out.textContent = JSON.stringify({{width: v.videoWidth, height: v.videoHeight, ready: v.readyState}}); }});
v.addEventListener('error', () => {{
  out.textContent = JSON.stringify({{width: 0, height: 0, ready: -1}}); }});
</script></body></html>"""


def _dump(page: Path) -> dict:
    result = subprocess.run(
        [browser(), *FLAGS, "--allow-file-access-from-files", "--virtual-time-budget=10000", "--dump-dom",
         page.as_uri()], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    found = re.search(r'<pre id="probe">(.*?)</pre>', result.stdout, re.S)
    if found is None or found.group(1) == "pending":
        raise AssertionError(f"the probe of {page.name} reported nothing: {result.stderr[-1500:]}")
    return json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&").replace("&lt;", "<")
                      .replace("&gt;", ">"))  # fmt: skip


def probe(page: Path, copy: Path) -> dict:
    """What the page shows once loaded (module doc); ``copy`` is where the probed copy is written (beside
    ``page``, so relative links still resolve)."""
    html = page.read_text()
    html = html.replace("default-src 'none';", "default-src 'none'; script-src 'unsafe-inline';")
    copy.write_text(html.replace("</body>", PAGE_PROBE + "</body>"))
    return _dump(copy)


def video_frame(video: Path) -> dict:
    """The decoded size of ``video``'s first frame (``width``, ``height``; ``ready`` >= 2: a frame)."""
    page = video.with_name(video.stem + ".probe.html")
    page.write_text(VIDEO_PROBE.format(src=video.name))
    try:
        return _dump(page)
    finally:
        page.unlink()
