"""The main job and the report: the smoke demo end to end, summary.json against its schema,
a self-contained report.html whose numbers all come from summary.json, videos, the wheel's files."""

from __future__ import annotations

import json
import re
import zipfile

import numpy as np
import pytest

from . import browser


# ------------------------------------------------------------------------------ the smoke demo
@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    from vlashield.cli.main import main

    out = tmp_path_factory.mktemp("demo") / "smoke"
    assert main(["demo", "--preset", "smoke", "--out", str(out)]) == 0
    return out


def _numeric_leaves(value, found):
    if isinstance(value, bool) or value is None:
        return found
    if isinstance(value, int | float):
        found.add(float(value))
    elif isinstance(value, dict):
        for v in value.values():
            _numeric_leaves(v, found)
    elif isinstance(value, list):
        for v in value:
            _numeric_leaves(v, found)
    return found


@pytest.mark.slow
def test_the_chosen_and_paper_arms_share_one_evaluation_when_they_are_one_shield(smoke):
    from vlashield.shield.artifact import shield_id

    tuning = smoke / "tuning"
    chosen = json.loads((tuning / "tuning.json").read_text())["chosen"]
    same = shield_id(tuning / "shield") == shield_id(tuning / "candidates" / "paper" / "shield")
    assert same == (chosen == "paper")
    pairs = [(smoke / "closed_loop" / arm / "pairs.jsonl").read_bytes() for arm in ("chosen", "paper")]
    # pair records carry each run's own step times: equal bytes mean one evaluation, copied
    assert (pairs[0] == pairs[1]) == same and b"ms_per_step" in pairs[0]


@pytest.mark.slow
def test_the_smoke_collection_ran_on_ray_workers_one_shard_each(smoke):
    from vlashield.pipeline import PRESETS
    from vlashield.rollout.dataset import RolloutDataset

    ds = RolloutDataset(smoke / "dataset", verify=True)
    assert len(ds.episodes) == len(PRESETS["smoke"].collect.episodes())
    assert {e["shard"] for e in ds.episodes} == {0, 1}  # both workers committed episodes


@pytest.mark.slow
def test_smoke_demo_summary_matches_its_schema(smoke):
    import jsonschema

    from vlashield.report.summary import load_schema, validate_summary

    summary = json.loads((smoke / "summary.json").read_text())
    jsonschema.validate(summary, load_schema())
    # value: the learned gate; view: the paper-faithful shield with view rectification
    assert set(summary["closed_loop"]) == {"chosen", "paper", "value", "view"}
    assert summary["closed_loop"]["value"]["gate"] == "learned value"
    view = summary["closed_loop"]["view"]
    assert view["gate"].endswith(", view-rectified") and "paper+view" in summary["tuning"]["candidates"]
    assert all(r["rectified"] == 0 for r in view["rows"])  # no camera turned: nominal and action noise
    assert summary["closed_loop"]["paper"]["gate"].startswith("hysteresis+nominal-aware+persistence")
    assert "value" in summary["tuning"]["candidates"]
    values = summary["branches"]["values"]
    assert set(values) == {"train", "val"} and all(
        set(v) == {"residual", "handover"} for v in values.values()
    )
    assert summary["stages"]["collect"]["seconds"] > 0 and summary["wall_seconds"] > 0
    assert summary["ablation"] and set(summary["ablation"]) >= {"A", "B", "C", "D"}
    broken = json.loads(json.dumps(summary))
    broken["closed_loop"]["chosen"]["rows"][0]["shield_sr"] = 1.5
    with pytest.raises(ValueError, match="closed_loop/chosen/rows/0/shield_sr"):
        validate_summary(broken)


@pytest.mark.slow
def test_smoke_report_is_self_contained_and_every_number_comes_from_the_summary(smoke):
    from vlashield.report.html import FIGURES

    html = (smoke / "report.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)  # no network requests
    sources = re.findall(r"<img [^>]*src=\"([^\"]+)\"", html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    for name in FIGURES:
        assert f'id="fig-{name}"' in html, f"figure {name} missing from the report"
    for section in ("detection", "calibration", "ablation", "correction", "closed-loop", "videos"):
        assert f'id="{section}"' in html
    summary = json.loads((smoke / "summary.json").read_text())
    leaves = _numeric_leaves(summary, set())
    cells = re.findall(r'<td class="num">([^<]*)</td>', html)
    assert len(cells) > 50
    for cell in cells:
        for number in re.findall(r"-?\d+(?:\.\d+)?", cell):
            digits = len(number.split(".")[1]) if "." in number else 0
            assert any(round(v, digits) == float(number) for v in leaves), (
                f"{number} ({cell!r}) not in summary"
            )


@pytest.mark.slow
def test_rerun_reuses_every_stage_and_report_rebuilds_the_same_page(smoke, capsys):
    from vlashield.cli.main import main

    records = {p.name: p.read_text() for p in (smoke / "stages").glob("*.json")}
    summary = json.loads((smoke / "summary.json").read_text())
    html = (smoke / "report.html").read_text()
    assert main(["demo", "--preset", "smoke", "--out", str(smoke)]) == 0
    assert capsys.readouterr().err.count("(reused:") == len(records)
    assert {p.name: p.read_text() for p in (smoke / "stages").glob("*.json")} == records
    assert main(["report", str(smoke)]) == 0
    rebuilt = json.loads((smoke / "summary.json").read_text())
    assert rebuilt["closed_loop"] == summary["closed_loop"] and rebuilt["phase1"] == summary["phase1"]
    assert (smoke / "report.html").read_text() == html
    assert main(["report", str(smoke / "nowhere")]) == 2
    assert "is missing" in capsys.readouterr().err


@pytest.mark.slow
def test_videos_rerun_only_the_report_stage_and_play_back(smoke):
    import imageio.v2 as imageio

    from vlashield.cli.main import main

    before = {p.name: p.read_text() for p in (smoke / "stages").glob("*.json") if p.stem != "report"}
    assert main(["demo", "--preset", "smoke", "--out", str(smoke), "--videos", "1"]) == 0
    after = {p.name: p.read_text() for p in (smoke / "stages").glob("*.json") if p.stem != "report"}
    assert after == before  # only the report stage's config changed
    videos = json.loads((smoke / "summary.json").read_text())["videos"]
    assert len(videos) == 1
    with imageio.get_reader(smoke / videos[0]["file"]) as reader:
        frames = [frame for frame in reader]
    assert len(frames) >= 10 and frames[0].shape[1] > frames[0].shape[0]  # side by side, strip below
    assert videos[0]["file"] in (smoke / "report.html").read_text()


@pytest.mark.slow
@pytest.mark.skipif(browser.browser() is None, reason=browser.MISSING)
def test_a_headless_browser_shows_the_report_offline_with_every_figure_table_and_video(smoke, tmp_path):
    from vlashield.cli.main import main

    summary = json.loads((smoke / "summary.json").read_text())
    if not summary["videos"]:  # run alone: film one pair first
        assert main(["demo", "--preset", "smoke", "--out", str(smoke), "--videos", "1"]) == 0
        summary = json.loads((smoke / "summary.json").read_text())
    # the checks can fail: a page that loads from the network, an image that does not decode, a file
    # that is no video
    bad = tmp_path / "bad.html"
    bad.write_text('<html><body><img alt="x" src="http://example.com/x.png">'
                   '<img alt="broken" src="data:image/png;base64,AAAA"></body></html>')  # fmt: skip
    assert "http://example.com/x.png" in browser.render(bad, tmp_path / "b.png", tmp_path / "b.json")[1]
    assert [i["width"] for i in browser.probe(bad, tmp_path / "bad_probe.html")["images"]] == [0, 0]
    (tmp_path / "no.mp4").write_bytes(b"not a video")
    assert browser.video_frame(tmp_path / "no.mp4")["width"] == 0

    result, requested = browser.render(smoke / "report.html", tmp_path / "r.png", tmp_path / "net.json")
    assert not requested, requested  # offline: nothing but the page itself and its data: URIs
    assert not browser.console_lines(result), browser.console_lines(result)  # no script or CSP errors
    page = browser.probe(smoke / "report.html", smoke / "report.probe.html")
    (smoke / "report.probe.html").unlink()
    figures = re.findall(r'<figure id="fig-([^"]+)"', (smoke / "report.html").read_text())
    assert len(page["images"]) == len(figures) >= 5
    assert all(i["complete"] and i["width"] > 0 and i["height"] > 0 for i in page["images"]), page["images"]
    held_out = [t for t in page["tables"] if t["section"].startswith("Held-out seeds")]
    assert held_out and {"Delta SR [95%]", "rescues", "harms"} <= set(held_out[0]["header"])
    assert any(h.startswith("5. Closed loop") for h in page["headings"])
    for video in summary["videos"]:
        frame = browser.video_frame(smoke / video["file"])
        assert frame["ready"] >= 2 and frame["width"] > frame["height"] > 0, (video["file"], frame)
    print(
        f"headless Chromium: {len(figures)} figures, {len(page['tables'])} tables, "
        f"{len(summary['videos'])} videos checked"
    )


def test_side_by_side_pads_the_shorter_run_and_moves_the_cursor():
    from vlashield.report.videos import SCALE, STRIP, side_by_side

    base = [np.full((8, 8, 3), 50, np.uint8)] * 3
    shield = [np.full((8, 8, 3), 200, np.uint8)] * 5
    strip = np.full((STRIP, 16 * SCALE, 3), 255, np.uint8)
    frames = side_by_side(base, shield, strip)
    assert len(frames) == 5 and frames[0].shape == (8 * SCALE + STRIP, 16 * SCALE, 3)
    assert (frames[4][0, 0] == 50).all() and (frames[4][0, -1] == 200).all()  # base held at its last frame
    cursor = [int(np.argmin(f[-1, :, 0])) for f in frames]
    assert cursor == sorted(cursor) and cursor[0] < cursor[-1]


def test_the_wheel_ships_the_policy_weights_schema_and_template(tmp_path):
    from .helpers import build_wheel

    wheel = build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in (
        "vlashield/policies/tinyvla/pretrained/model.safetensors",
        "vlashield/policies/tinyvla/pretrained/config.json",
        "vlashield/policies/tinyvla/pretrained/MODEL_CARD.md",
        "vlashield/report/summary.schema.json",
        "vlashield/report/template.html",
    ):
        assert needed in names, f"{needed} is not in the wheel"


def test_the_cli_offers_exactly_the_pipeline_presets():
    from vlashield.cli.demo_cmd import PRESET_NAMES
    from vlashield.pipeline import PRESETS

    assert tuple(PRESETS) == PRESET_NAMES
