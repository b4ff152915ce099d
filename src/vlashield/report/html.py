"""``DIR/report.html``: one self-contained page (figures embedded as data URIs, no network requests) with
the paper's §4.1.1-4.1.4 in order, every number read from ``DIR/summary.json``."""

from __future__ import annotations

import base64
import json
from importlib import resources
from pathlib import Path
from typing import Any

from vlashield.io import atomic_write_text
from vlashield.layout import ARMS

__all__ = ["FIGURES", "build_report", "draw_figures"]

PHASE_FIGURES = (
    "figure2_probe_auc",
    "figure3_lda",
    "figure4_conceptor_quota",
    "figure5_reliability",
    "figure6_gate_sweep",
)  # drawn by Phase 1/2 into DIR/phase1/
FIGURES = (*PHASE_FIGURES, "forest", "gate_traces")  # the last two drawn here into DIR/figures/
TRACES = 6  # pairs in the gate-trace figure


def _figure_path(run: Path, name: str) -> Path:
    return run / ("phase1" if name in PHASE_FIGURES else "figures") / f"{name}.png"


def draw_figures(run: str | Path, summary: dict[str, Any]) -> None:
    """The forest plot and the gate traces from the stored pairs of the chosen arm."""
    from vlashield.io import read_jsonl
    from vlashield.report.figures import forest_plot, gate_trace_plot, select_pairs

    run = Path(run)
    forest_plot({arm: a["rows"] for arm, a in summary["closed_loop"].items()}, _figure_path(run, "forest"))
    pairs = read_jsonl(run / "closed_loop" / "chosen" / "pairs.jsonl")
    gate = json.loads((run / ARMS["chosen"] / "shield.json").read_text())["config"]["gate"]
    gate_trace_plot(select_pairs(pairs, TRACES), gate, _figure_path(run, "gate_traces"))


def _f(digits: int, sign: str = ""):
    return lambda v: "n/a" if v is None else f"{v:{sign}.{digits}f}"


def build_report(run: str | Path) -> Path:
    """Draw the closed-loop figures and write ``RUN/report.html`` from ``RUN/summary.json``."""
    import jinja2
    from markupsafe import Markup, escape

    run = Path(run)
    path = run / "summary.json"
    if not path.exists():
        raise ValueError(f"{path} is missing: the demo writes it (vla-shield demo --out {run})")
    summary = json.loads(path.read_text())
    draw_figures(run, summary)

    def fig(name: str, caption: str) -> str:
        png = _figure_path(run, name)
        if not png.exists():
            return f'<p class="note">{caption.split(":")[0]}: not drawn in this run ({png.name} missing).</p>'
        data = base64.b64encode(png.read_bytes()).decode()
        return (
            f'<figure id="fig-{name}"><img alt="{name}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>"
        )

    def ci(interval) -> str:
        return "" if interval is None else f"[{interval[0]:.2f}, {interval[1]:.2f}]"

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    template = env.from_string(resources.files("vlashield.report").joinpath("template.html").read_text())
    html = template.render(
        s=summary,
        title=run.name,
        fig=lambda name, caption: Markup(fig(name, caption)),
        ci=ci,
        f1=_f(1),
        f2=_f(2),
        f3=_f(3),
        sf2=_f(2, "+"),
        sf3=_f(3, "+"),
    )
    atomic_write_text(run / "report.html", html)
    return run / "report.html"
