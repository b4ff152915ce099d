"""``vla-shield``: entry point and subcommand tree. Each command module adds its own parser."""

from __future__ import annotations

import argparse
import sys

from vlashield import __version__
from vlashield.cli import (
    collect_cmd,
    correction_cmd,
    demo_cmd,
    env_cmd,
    policy_cmd,
    record_cmd,
    risk_cmd,
    shield_cmd,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vla-shield",
        description="Inference-time activation shield for frozen vision-language-action policies.",
    )
    parser.add_argument("--version", action="version", version=f"vla-shield {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (
        demo_cmd,
        env_cmd,
        record_cmd,
        policy_cmd,
        collect_cmd,
        risk_cmd,
        correction_cmd,
        shield_cmd,
    ):
        module.add_parser(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ValueError, RuntimeError, OSError, KeyError) as err:
        print(f"vla-shield: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
