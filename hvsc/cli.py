"""Command-line entry point `hvsc`.

Every error is one line on stderr that names the problem (file, field,
flag or folder): exit status 2 for bad input, 1 for a run that failed,
130 / 143 for a run stopped by SIGINT / SIGTERM (after its log was
finished and the report of what was logged written, see engine.signals).
A traceback only with ``--debug``.

One form for all of them, argparse's own: ``PROG: error: MESSAGE``, PROG
the command (``hvsc run``, ``hvsc fmu export``; ``hvsc`` before a command is
known), whether argparse, the command or this module's last resort says it
(engine.outputs.error_line): a usage error and an error of the run it
started read alike, and a script can take the message after ``error: ``.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from engine.signals import graceful_stop
from hvsc import __version__
from hvsc.outputs import OutputError, WriteError, error_line, print_error
from plant.config import ConfigError, ParameterError

DISK_ERRNOS = frozenset((errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS))
"""What a full disk, a file-size limit or a read-only file system raise."""


class _Parser(argparse.ArgumentParser):
    """argparse, but its errors are one line like every other error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, error_line(self.prog, f"{message} (see {self.prog} --help)") + "\n")

    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:  # fmt: skip
        """argparse's, but arguments no parser took are the command's error
        (``hvsc run: error: unrecognized arguments``), not the top parser's."""
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            prog = getattr(parsed, "prog", self.prog)
            self.exit(2, error_line(prog, f"unrecognized arguments: {' '.join(extras)} (see "
                                    f"{prog} --help)") + "\n")  # fmt: skip
        return parsed


def build_parser() -> argparse.ArgumentParser:
    from hvsc import (
        fmu_cmd,
        hil_cmd,
        indices_cmd,
        linearize_cmd,
        run_cmd,
        sweep_cmd,
        tune_cmd,
        vcan_cmd,
    )

    parser = _Parser(
        prog="hvsc",
        description="Simulator for the redundantly actuated 4-SPS/S hydraulic platform.",
    )
    parser.add_argument("--version", action="version", version=f"hvsc {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an unexpected error"
    )
    sub = parser.add_subparsers(title="subcommands", metavar="COMMAND", required=True)
    indices_cmd.add_parser(sub)
    linearize_cmd.add_parser(sub)
    run_cmd.add_parsers(sub)
    hil_cmd.add_parser(sub)
    vcan_cmd.add_parser(sub)
    sweep_cmd.add_parser(sub)
    tune_cmd.add_parser(sub)
    fmu_cmd.add_parser(sub)
    _name_commands(parser)
    return parser


def _name_commands(parser: argparse.ArgumentParser) -> None:
    """Each command's parser leaves its prog (``hvsc run``, ``hvsc fmu export``)
    in the namespace as ``prog``: the name its errors are said in. (A nested
    command's default is set after its parent's and so wins.)"""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command in action.choices.values():
                command.set_defaults(prog=command.prog)
                _name_commands(command)


def main(argv: Sequence[str] | None = None) -> int:
    code = _main(argv)
    if argv is None and getattr(sys.modules.get("controller.fmu"), "LIBRARY_LOADED", False):
        # A controller FMU's library teardown at exit can abort the process and
        # turn this exit status into 134: pythonfmu 0.7.0's did ("corrupted
        # double-linked list", 6 of 8 runs for its simplest FMU), which
        # controller.pythonfmu_guard now prevents; FMUs of other tools are not
        # known to be safe, so leave without running their teardown.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a one-line usage error
        return int(exc.code or 0)
    prog: str = getattr(args, "prog", parser.prog)
    try:
        with graceful_stop():
            return int(args.func(args))
    except WriteError as exc:  # a full disk during a run: the run failed, not its input
        print_error(prog, str(exc))
        return 1
    except (ConfigError, ParameterError, OutputError) as exc:
        print_error(prog, str(exc))
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (SIGINT)", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        if isinstance(exc, OSError) and exc.errno in DISK_ERRNOS:
            # a writer not wrapped in engine.outputs: still one line naming the file
            where = f"{exc.filename}: " if exc.filename else ""
            print_error(prog, f"{where}cannot write ({os.strerror(exc.errno)})")
            return 1
        what = str(exc).strip().splitlines()
        print_error(prog, f"{type(exc).__name__}: {what[-1] if what else ''} "
                    "(run with --debug for the traceback)")  # fmt: skip
        return 1


if __name__ == "__main__":
    sys.exit(main())
