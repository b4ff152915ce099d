"""Print what one suite of this CI run did, from pytest's JUnit XML: ``suite_line.py XML LABEL``."""

import sys
import xml.etree.ElementTree as ET

path, label = sys.argv[1], sys.argv[2]
try:
    cases = list(ET.parse(path).iter("testcase"))
except (OSError, ET.ParseError) as err:
    print(f"ci: {label}: did not run ({err})")
    sys.exit(0)
ended = [next((c.tag for c in case if c.tag in ("skipped", "failure", "error")), "passed") for case in cases]
counts = {kind: ended.count(kind) for kind in ("passed", "failure", "error", "skipped")}
print(
    f"ci: {label}: {counts['passed']} passed, {counts['failure'] + counts['error']} failed, "
    f"{counts['skipped']} skipped"
)
