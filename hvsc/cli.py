"""Command-line entry point `hvsc`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hvsc import __version__
from plant.config import ConfigError, ParameterError


def build_parser() -> argparse.ArgumentParser:
    from hvsc import hil_cmd, indices_cmd, linearize_cmd, run_cmd

    parser = argparse.ArgumentParser(
        prog="hvsc",
        description="Simulator for the redundantly actuated 4-SPS/S hydraulic platform.",
    )
    parser.add_argument("--version", action="version", version=f"hvsc {__version__}")
    sub = parser.add_subparsers(title="subcommands", metavar="COMMAND", required=True)
    indices_cmd.add_parser(sub)
    linearize_cmd.add_parser(sub)
    run_cmd.add_parsers(sub)
    hil_cmd.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ConfigError, ParameterError) as exc:
        print(f"hvsc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hvsc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
