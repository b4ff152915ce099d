"""Reusable stages: a stage reruns when its config or a stage it reads changed, and only then."""

from __future__ import annotations

import json

import pytest

from vlashield.stages import StageRunner


def test_stages_are_reused_and_a_changed_config_reruns_its_dependants_only(tmp_path):
    calls = []

    def pipeline(a_cfg, b_cfg, c_cfg):
        runner = StageRunner(tmp_path)
        for name, cfg, deps in (("a", a_cfg, ()), ("b", b_cfg, ("a",)), ("c", c_cfg, ())):
            out = tmp_path / name

            def work(name=name, out=out, cfg=cfg):
                calls.append(name)
                out.mkdir(exist_ok=True)
                (out / "made").write_text(str(cfg))
                return {"cfg": cfg}

            runner.run(name, cfg, work, depends=deps, outputs=[out])
        return runner

    pipeline(1, 1, 1)
    assert calls == ["a", "b", "c"]
    runner = pipeline(1, 1, 1)
    assert calls == ["a", "b", "c"] and all(r["reused"] for r in runner.records.values())
    (tmp_path / "b" / "stale").write_text("from the old config")
    pipeline(2, 1, 1)  # a changed: a and b (which reads a) rerun, c does not
    assert calls[3:] == ["a", "b"]
    assert not (tmp_path / "b" / "stale").exists()  # a changed stage's outputs are removed first
    record = json.loads((tmp_path / "stages" / "b.json").read_text())
    assert record["status"] == "done" and record["result"] == {"cfg": 1}
    assert set(record["versions"]) >= {"python", "torch", "numpy", "vla-shield"}
    # a killed stage (record left "running" with the same key) runs again over its outputs
    killed = json.loads((tmp_path / "stages" / "c.json").read_text()) | {"status": "running"}
    (tmp_path / "stages" / "c.json").write_text(json.dumps(killed))
    (tmp_path / "c" / "partial").write_text("resume me")
    pipeline(2, 1, 1)
    assert calls[5:] == ["c"] and (tmp_path / "c" / "partial").exists()
    # a deleted output reruns its stage
    (tmp_path / "a" / "made").unlink()
    (tmp_path / "a").rmdir()
    pipeline(2, 1, 1)
    assert calls[6:] == ["a"]  # same key for a, so b stays reused
    (tmp_path / "stages" / "a.json").write_text("{torn")
    with pytest.raises(ValueError, match="corrupt stage record"):
        pipeline(2, 1, 1)
