import argparse
import json
import subprocess
import sys

import pytest

from vlashield.cli.main import build_parser, main


def commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[list[str]]:
    """Every command path of the real parser: the root, each subcommand and theirs, depth first."""
    found = [list(prefix)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += commands(sub, (*prefix, name))
    return found


COMMANDS = commands(build_parser())


def test_the_walk_finds_the_commands_a_list_once_missed():
    assert {("select-risk",), ("intervals",), ("demos", "record"), ("report",)} <= {
        tuple(c) for c in COMMANDS
    }


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "root")
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*command, "--help"])
    assert exc.value.code == 0
    assert "usage: vla-shield" in capsys.readouterr().out


@pytest.mark.slow
def test_env_check_json_report():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlashield.cli.main",
            "env",
            "check",
            "--json",
            "--tasks",
            "push",
            "--episodes",
            "2",
            "--speed-steps",
            "20",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(proc.stdout)
    assert report["renderer"] in ("egl", "osmesa")
    assert report["steps_per_s"]["push"] > 0
    from vlashield.rollout.check import CHECK_VARIANTS

    assert list(report["expert_success"]) == list(CHECK_VARIANTS)
    assert "joint_noise/intermittent" in CHECK_VARIANTS
    cell = report["expert_success"]["nominal"]["push"]
    assert cell["n"] == 2 and 0 <= cell["ci95"][0] <= cell["success_rate"] <= cell["ci95"][1] <= 1


def test_unknown_task_is_a_clear_cli_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["env", "check", "--tasks", "juggle"])
    assert exc.value.code == 2
    assert "unknown task 'juggle'" in capsys.readouterr().err


def test_demos_record_and_info(tmp_path, capsys):
    out = tmp_path / "demos"
    assert (
        main(
            [
                "demos",
                "record",
                "--out",
                str(out),
                "--tasks",
                "button-press",
                "--episodes",
                "1",
                "--image-size",
                "32",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["demos", "info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["button-press"]["kept"] == 1 and summary["button-press"]["steps"] > 20


def test_progress_prints_plain_lines_where_the_console_is_not_a_terminal(monkeypatch):
    """rich draws only a finished bar into a log file: a long job there prints a line now and then."""
    import io
    import time

    from rich.console import Console

    from vlashield.cli import common

    def work(progress):
        for done in range(1, 4):
            time.sleep(0.02)
            progress(done, 3)
        return "result"

    for terminal, lines in ((False, ["pairs: 1/3, ", "pairs: 2/3, "]), (True, [])):
        log = io.StringIO()
        monkeypatch.setattr(common, "console", Console(file=log, force_terminal=terminal, width=100))
        monkeypatch.setattr(common, "LOG_EVERY_S", 0.01)
        assert common.with_progress("pairs", work) == "result"
        printed = [line for line in log.getvalue().splitlines() if line.startswith("pairs: ")]
        assert [line[: len(want)] for line, want in zip(printed, lines)] == lines
        assert len(printed) == len(lines)  # the finished task prints no line of its own (its bar shows it)
        if not terminal:
            # the estimate: the rate since the first count (a resumed job's first count is its start)
            assert "s left" not in printed[0] and "s left" in printed[1] and "3/3" in log.getvalue()


def test_a_bar_shared_by_several_candidates_logs_each_of_them(monkeypatch):
    import io
    import time

    from rich.console import Console

    from vlashield.cli import common

    def work(progress):  # two candidates of two pairs each, on one bar
        for name in ("residual", "replan"):
            for done in (1, 2):
                time.sleep(0.02)
                progress(done, 2, name)

    log = io.StringIO()
    monkeypatch.setattr(common, "console", Console(file=log, force_terminal=False, width=100))
    monkeypatch.setattr(common, "LOG_EVERY_S", 0.01)
    common.with_progress("tuning pairs", work)
    printed = [line for line in log.getvalue().splitlines() if line.startswith("tuning pairs: ")]
    assert any(line.startswith("tuning pairs: replan: 1/2") for line in printed), printed
    assert any(line.startswith("tuning pairs: residual: 1/2") for line in printed), printed


def test_a_resumed_job_estimates_its_time_left_from_where_it_resumed(monkeypatch):
    """A training resumed at step 900 of 1000 that takes 0.02 s a step has about 2 s left, not the 0.02 s
    that counting all 900 earlier steps into this run's time would say."""
    import io
    import re
    import time

    from rich.console import Console

    from vlashield.cli import common

    def work(progress):
        for done in range(900, 1000, 10):
            progress(done, 1000)
            time.sleep(0.2)  # 10 steps of 0.02 s

    log = io.StringIO()
    monkeypatch.setattr(common, "console", Console(file=log, force_terminal=False, width=100))
    monkeypatch.setattr(common, "LOG_EVERY_S", 0.01)
    common.with_progress("training", work)
    left = [float(x) for x in re.findall(r"~(\d+) s left", log.getvalue())]
    assert left and all(0 <= x <= 3 for x in left) and left[0] >= 1, log.getvalue()
