"""Print whether the report's browser test ran in this CI run, from pytest's JUnit XML (argv[1])."""

import sys
import xml.etree.ElementTree as ET

NAME = "test_a_headless_browser_shows_the_report_offline"
outcome = "not collected"
try:
    cases = [c for c in ET.parse(sys.argv[1]).iter("testcase") if c.get("name", "").startswith(NAME)]
except (OSError, ET.ParseError) as err:
    cases, outcome = [], f"no test report ({err})"
if cases:
    ended = [c for c in cases[0] if c.tag in ("skipped", "failure", "error")]
    outcome = f"{ended[0].tag}: {ended[0].get('message', '')}" if ended else "passed"
print(f"ci: browser test (headless Chromium, the smoke demo's report.html): {outcome}")
