"""README's headline tables are what the stored results render (benchmarks/results_page.py)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


def _page():
    spec = importlib.util.spec_from_file_location("results_page", ROOT / "benchmarks" / "results_page.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_tables_are_what_the_results_render():
    page = _page()
    for path in page.pages():
        text = path.read_text()
        assert page.render(text) == text, (
            f"{path.name}'s tables differ: run python benchmarks/results_page.py"
        )
    text = (ROOT / "README.md").read_text()
    stale = text.replace("| image_blur | 300 |", "| image_blur | 301 |", 1)
    assert stale != text and page.render(stale) == text  # a hand-edited figure is rendered back
    with pytest.raises(ValueError, match="results:risk_head"):
        page.render(text.replace("<!-- results:risk_head -->", ""), page.REQUIRED["README.md"])
    with pytest.raises(ValueError, match="unknown results table"):
        page.render("<!-- results:nothing -->\nx\n<!-- /results:nothing -->")


def test_blocks_pool_by_their_paired_counts():
    page = _page()
    a = {"n": 100, "base_sr": 0.48, "rescues": 34, "harms": 4}
    b = {"n": 100, "base_sr": 0.66, "rescues": 19, "harms": 5}
    both = page.pooled([a, b])
    assert both["n"] == 200 and (both["rescues"], both["harms"]) == (53, 9)
    assert both["base_sr"] == pytest.approx(0.57) and both["delta"] == pytest.approx(0.22)
    assert both["ci"][0] < 0.22 < both["ci"][1]
    alone = page.pooled([a])
    assert (
        alone["delta"] == pytest.approx(0.30)
        and alone["ci"][1] - alone["ci"][0] > both["ci"][1] - both["ci"][0]
    )
